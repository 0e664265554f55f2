"""Registers fiveshot's own message types from their ROS 2 package's .msg files with rosbags
(no fiveshot code involved) and decodes CDR payloads with them.

Usage: rosbags_decode.py PACKAGE_DIR SAMPLES_JSON
SAMPLES_JSON: [{"type": "fiveshot_msgs/msg/Target", "cdr_hex": "..."}, ...]
Prints one JSON object per sample: the decoded message's fields (nested messages as dicts,
arrays as lists)."""

import json
import pathlib
import sys

from rosbags.typesys import Stores, get_typestore, get_types_from_msg


def plain(value):
    if hasattr(value, "__dataclass_fields__"):
        return {
            k: plain(getattr(value, k))
            for k in value.__dataclass_fields__
            if k != "__msgtype__" and not k.isupper()
        }
    if hasattr(value, "tolist"):
        return value.tolist()
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    return value


def main():
    package, samples = pathlib.Path(sys.argv[1]), json.loads(pathlib.Path(sys.argv[2]).read_text())
    store = get_typestore(Stores.ROS2_HUMBLE)
    types = {}
    for f in sorted(package.glob("msg/*.msg")):
        types.update(get_types_from_msg(f.read_text(), f"{package.name}/msg/{f.stem}"))
    store.register(types)
    out = []
    for s in samples:
        msg = store.deserialize_cdr(bytes.fromhex(s["cdr_hex"]), s["type"])
        out.append(plain(msg))
    print(json.dumps(out))


if __name__ == "__main__":
    main()
