"""Reads a fiveshot episode with the standard Python MCAP tools (mcap + mcap-ros2-support),
decoding every message from its ros2msg schema alone, and prints a JSON summary on stdout."""
import json
import sys

from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

path = sys.argv[1]
out = {"counts": {}, "first": {}, "schemas": {}, "metadata": {}, "attachments": []}
with open(path, "rb") as f:
    reader = make_reader(f, decoder_factories=[DecoderFactory()])
    header = reader.get_header()
    out["profile"] = header.profile
    summary = reader.get_summary()
    for ch in summary.channels.values():
        schema = summary.schemas[ch.schema_id]
        out["schemas"][ch.topic] = [schema.name, schema.encoding, ch.message_encoding]
    for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=True):
        topic = channel.topic
        out["counts"][topic] = out["counts"].get(topic, 0) + 1
        if topic in out["first"]:
            continue
        if topic == "/joint_states":
            out["first"][topic] = {
                "stamp_ns": decoded.header.stamp.sec * 10**9 + decoded.header.stamp.nanosec,
                "name": list(decoded.name),
                "position": list(decoded.position),
            }
        elif topic.endswith("/compressed"):
            out["first"][topic] = {"format": decoded.format, "bytes": len(decoded.data)}
        elif topic.startswith("/camera/") and topic.endswith("/image"):
            out["first"][topic] = {
                "width": decoded.width,
                "height": decoded.height,
                "encoding": decoded.encoding,
                "bytes": len(decoded.data),
            }
        elif topic.endswith("/camera_info"):
            out["first"][topic] = {"k": list(decoded.k), "width": decoded.width}
    for m in reader.iter_metadata():
        out["metadata"][m.name] = dict(m.metadata)
    for a in reader.iter_attachments():
        out["attachments"].append([a.name, a.media_type, len(a.data)])
json.dump(out, sys.stdout)
