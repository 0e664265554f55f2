#!/usr/bin/env python3
"""Converts a legacy (pre-1.6, non-zip) PyTorch state-dict file to safetensors, without torch.

Usage: torch_legacy_to_safetensors.py IN.pth OUT.safetensors

The legacy format (torch/serialization.py `_legacy_load`) is five pickles and raw data:
magic number, protocol version, sys info, the state dict (tensors refer to storages by a
persistent id), the list of storage keys in file order; then, per storage, an int64 element
count and the elements (little-endian here). Only the Python standard library is used, so
`.ci/setup` can run it with the system python3.
"""
import collections
import json
import pickle
import struct
import sys

MAGIC = 0x1950A86A20F9469CFC6C
PROTOCOL = 1001

# torch storage class name -> (safetensors dtype, element size, struct code)
STORAGES = {
    "FloatStorage": ("F32", 4, "f"),
    "DoubleStorage": ("F64", 8, "d"),
    "HalfStorage": ("F16", 2, "e"),
    "LongStorage": ("I64", 8, "q"),
    "IntStorage": ("I32", 4, "i"),
    "ByteStorage": ("U8", 1, "B"),
}


class StorageType:
    def __init__(self, name):
        if name not in STORAGES:
            raise ValueError(f"unsupported storage type torch.{name}")
        self.name = name
        self.dtype, self.itemsize, self.code = STORAGES[name]


class Storage:
    def __init__(self, stype, key, numel):
        self.stype, self.key, self.numel = stype, key, numel
        self.data = None


class Tensor:
    def __init__(self, storage, offset, size, stride):
        self.storage, self.offset, self.size, self.stride = storage, offset, tuple(size), tuple(stride)


def rebuild_tensor_v2(storage, storage_offset, size, stride, requires_grad=False, hooks=None, *rest):
    return Tensor(storage, storage_offset, size, stride)


class LegacyUnpickler(pickle.Unpickler):
    def __init__(self, f, storages):
        super().__init__(f)
        self.storages = storages

    def find_class(self, module, name):
        if module == "collections" and name == "OrderedDict":
            return collections.OrderedDict
        if module == "torch._utils" and name in ("_rebuild_tensor_v2", "_rebuild_tensor"):
            return rebuild_tensor_v2
        if module == "torch" and name.endswith("Storage"):
            return StorageType(name)
        raise pickle.UnpicklingError(f"refusing to load {module}.{name}")

    def persistent_load(self, saved_id):
        kind = saved_id[0]
        if kind != "storage":
            raise pickle.UnpicklingError(f"unsupported persistent id {kind!r}")
        stype, key, _location, numel, view = saved_id[1:]
        if view is not None:
            raise pickle.UnpicklingError("storage views are not supported")
        if key not in self.storages:
            self.storages[key] = Storage(stype, key, numel)
        return self.storages[key]


def load(path):
    with open(path, "rb") as f:
        if pickle.load(f) != MAGIC:
            raise ValueError(f"{path}: not a legacy torch file (bad magic number)")
        if pickle.load(f) != PROTOCOL:
            raise ValueError(f"{path}: unsupported protocol version")
        info = pickle.load(f)
        if not info.get("little_endian", True):
            raise ValueError(f"{path}: big-endian files are not supported")
        storages = {}
        state = LegacyUnpickler(f, storages).load()
        keys = pickle.load(f)
        for key in keys:
            st = storages[key]
            (numel,) = struct.unpack("<q", f.read(8))
            if numel != st.numel:
                raise ValueError(f"{path}: storage {key} has {numel} elements, expected {st.numel}")
            st.data = f.read(numel * st.stype.itemsize)
            if len(st.data) != numel * st.stype.itemsize:
                raise ValueError(f"{path}: truncated storage {key}")
    if "state_dict" in state and isinstance(state["state_dict"], dict):
        state = state["state_dict"]
    return state


def tensor_bytes(t):
    """Row-major bytes of a tensor (copies element by element only when it is not contiguous)."""
    item = t.storage.stype.itemsize
    n = 1
    for s in t.size:
        n *= s
    contiguous, expect = [], 1
    for s in reversed(t.size):
        contiguous.append(expect)
        expect *= s
    contiguous = tuple(reversed(contiguous))
    if all(st == c or sz == 1 for st, c, sz in zip(t.stride, contiguous, t.size)):
        return t.storage.data[t.offset * item:(t.offset + n) * item]
    out = bytearray()
    idx = [0] * len(t.size)
    for _ in range(n):
        off = t.offset + sum(i * s for i, s in zip(idx, t.stride))
        out += t.storage.data[off * item:(off + 1) * item]
        for d in reversed(range(len(idx))):
            idx[d] += 1
            if idx[d] < t.size[d]:
                break
            idx[d] = 0
    return bytes(out)


def save_safetensors(tensors, path, metadata=None):
    header, blobs, offset = {}, [], 0
    for name, t in tensors.items():
        data = tensor_bytes(t)
        header[name] = {"dtype": t.storage.stype.dtype, "shape": list(t.size),
                        "data_offsets": [offset, offset + len(data)]}
        blobs.append(data)
        offset += len(data)
    if metadata:
        header["__metadata__"] = metadata
    raw = json.dumps(header, separators=(",", ":")).encode()
    raw += b" " * (-len(raw) % 8)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(raw)))
        f.write(raw)
        for b in blobs:
            f.write(b)


def main():
    if len(sys.argv) != 3:
        sys.exit("usage: torch_legacy_to_safetensors.py IN.pth OUT.safetensors")
    src, dst = sys.argv[1], sys.argv[2]
    state = load(src)
    tensors = collections.OrderedDict((k, v) for k, v in state.items() if isinstance(v, Tensor))
    save_safetensors(tensors, dst + ".tmp", {"source": src.rsplit("/", 1)[-1], "format": "pt"})
    import os
    os.replace(dst + ".tmp", dst)
    print(f"wrote {len(tensors)} tensors to {dst}")


if __name__ == "__main__":
    main()
