"""Rewrite a LANet safetensors file with every CAIP threshold (tensors named `*.theta`) set to one value.

Used for the shipped model (MODEL_CARD.md): its learned thresholds fell below every edge score during
training, so inference would prune every agent-map edge. Only the standard library is needed.

    python3 models/recipes/set_caip_theta.py IN.safetensors OUT.safetensors THETA
"""
import json
import struct
import sys


def read(path):
    raw = open(path, "rb").read()
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8 : 8 + n])
    data = raw[8 + n :]
    meta = header.pop("__metadata__", None)
    tensors = {}
    for name, info in header.items():
        start, end = info["data_offsets"]
        tensors[name] = (info["dtype"], info["shape"], bytes(data[start:end]))
    return tensors, meta


def write(path, tensors, meta):
    header, chunks, offset = {}, [], 0
    for name in sorted(tensors):
        dtype, shape, blob = tensors[name]
        header[name] = {"dtype": dtype, "shape": shape, "data_offsets": [offset, offset + len(blob)]}
        offset += len(blob)
        chunks.append(blob)
    if meta:
        header["__metadata__"] = meta
    text = json.dumps(header).encode()
    text += b" " * ((8 - len(text) % 8) % 8)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(text)) + text + b"".join(chunks))


def main():
    if len(sys.argv) != 4:
        sys.exit(__doc__)
    src, dst, theta = sys.argv[1], sys.argv[2], float(sys.argv[3])
    tensors, meta = read(src)
    changed = 0
    for name, (dtype, shape, blob) in list(tensors.items()):
        if name.endswith(".theta"):
            if dtype != "F32" or shape != [1]:
                sys.exit(f"{src}: {name} is {dtype} {shape}, expected F32 [1]")
            print(f"{name}: {struct.unpack('<f', blob)[0]:.4f} -> {theta}")
            tensors[name] = (dtype, shape, struct.pack("<f", theta))
            changed += 1
    if changed == 0:
        sys.exit(f"{src}: no CAIP threshold found")
    write(dst, tensors, meta)


if __name__ == "__main__":
    main()
