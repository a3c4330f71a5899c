"""The safetensors layout, standard library only (Debian 12 packages no Python safetensors library):
an 8-byte little-endian header length, a JSON header of dtype, shape and byte offsets per tensor, then
the tensors' bytes. Used by scripts/probe_lib.py (numpy arrays) and tests/cli/cli_test.py (no numpy)."""
import json
import struct


def write(path, tensors):
    """tensors: name -> (dtype code such as "F32" or "I64", shape, the tensor's little-endian bytes)."""
    header, blobs, offset = {}, [], 0
    for name, (dtype, shape, data) in tensors.items():
        header[name] = {"dtype": dtype, "shape": list(shape), "data_offsets": [offset, offset + len(data)]}
        blobs.append(data)
        offset += len(data)
    text = json.dumps(header).encode()
    text += b" " * (-len(text) % 8)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(text)) + text + b"".join(blobs))


def read(path):
    """name -> (dtype code, shape, bytes), the metadata entry left out."""
    with open(path, "rb") as f:
        raw = f.read()
    n = struct.unpack("<Q", raw[:8])[0]
    out = {}
    for name, v in json.loads(raw[8:8 + n]).items():
        if name != "__metadata__":
            begin, end = v["data_offsets"]
            out[name] = (v["dtype"], v["shape"], raw[8 + n + begin:8 + n + end])
    return out
