"""Reference files for tests/io_test.cpp, made by tools other than fcm: numpy's np.save / write_array, and
a safetensors writer written here from the format description (the safetensors package is not installed):
an 8-byte little-endian u64 header length N, N bytes of JSON, then the data buffer.
BF16 bits come from torch (round to nearest even), F16 bits from numpy, so the C++ codecs are checked
against independent implementations.
Regenerate: /usr/bin/python3 tests/parity/gen_io.py
"""
import json
import os
import struct

import numpy as np
import torch

from fixture_io import FIXTURES

OUT = os.path.join(FIXTURES, "io_ref")


def write_safetensors(path, tensors, metadata=None, order=None):
    """tensors: name -> (dtype string, shape, raw little-endian bytes). `order` lays the data buffer out in
    that name order (the header keeps whatever order json gives), so a reader cannot rely on sorted data."""
    header = {}
    if metadata:
        header["__metadata__"] = metadata
    offset = 0
    chunks = []
    for name in order or sorted(tensors):
        dtype, shape, raw = tensors[name]
        header[name] = {"dtype": dtype, "shape": list(shape), "data_offsets": [offset, offset + len(raw)]}
        offset += len(raw)
        chunks.append(raw)
    text = json.dumps(header, separators=(",", ":")).encode("utf-8")
    text += b" " * ((8 - len(text) % 8) % 8)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(text)))
        f.write(text)
        for c in chunks:
            f.write(c)


def f32(a):
    return np.ascontiguousarray(np.asarray(a, dtype="<f4")).tobytes()


def main():
    os.makedirs(OUT, exist_ok=True)
    for old in os.listdir(OUT):
        os.remove(os.path.join(OUT, old))

    a = np.array([[1.0, -2.5, 3.25], [1e-3, 65504.0, -0.0]], dtype=np.float32)
    # BF16 rounding cases: ties to even (down and up), just above a tie, negative, overflow, float
    # subnormals, specials.
    src = np.array([1.0, 1 + 2**-8, 1 + 3 * 2**-8, 1 + 2**-8 + 2**-20, -(1 + 3 * 2**-8), 3.0e38,
                    np.finfo(np.float32).max, 2.0**-149, 2.0**-133 + 2.0**-134, 1e-40, np.inf, -np.inf, np.nan,
                    -0.0, 0.1, -123.456], dtype=np.float32)
    bf = torch.from_numpy(src).to(torch.bfloat16)
    bf_bits = bf.view(torch.int16).numpy().astype("<i2").tobytes()
    bf_as_f32 = bf.to(torch.float32).numpy()
    h = np.array([1.0, -2.0, 65504.0, 2.0**-24, 1023 * 2.0**-24, 2.0**-14, -(2.0**-24), np.inf, -np.inf,
                  np.nan, -0.0, 1.0 / 3.0], dtype=np.float16)
    d = np.array([np.pi, -1e-300, 1e300], dtype="<f8")
    tensors = {
        "f32": ("F32", a.shape, f32(a)),
        "bf16": ("BF16", src.shape, bf_bits),
        "bf16_src": ("F32", src.shape, f32(src)),
        "bf16_as_f32": ("F32", src.shape, f32(bf_as_f32)),
        "f16": ("F16", h.shape, h.astype("<f2").tobytes()),
        "f16_as_f32": ("F32", h.shape, f32(h.astype(np.float32))),
        "f64": ("F64", d.shape, d.tobytes()),
        "scalar": ("F32", (), f32(np.float32(7.0))),
        "empty": ("F32", (0, 3), b""),
    }
    write_safetensors(os.path.join(OUT, "ref.safetensors"), tensors,
                      metadata={"format": "pt", "made_by": "gen_io.py"}, order=sorted(tensors, reverse=True))

    np.save(os.path.join(OUT, "f32_2x3.npy"), a)
    np.save(os.path.join(OUT, "f64_2x3x4.npy"), np.arange(24, dtype=np.float64).reshape(2, 3, 4) / 8.0)
    np.save(os.path.join(OUT, "i64_5.npy"), np.array([-3, 0, 1, 2**40, 7], dtype=np.int64))
    np.save(os.path.join(OUT, "i32_2x2.npy"), np.array([[1, -2], [3, 2**31 - 1]], dtype=np.int32))
    np.save(os.path.join(OUT, "f64_scalar.npy"), np.float64(2.5))
    np.save(os.path.join(OUT, "f64_fortran.npy"), np.asfortranarray(np.arange(6, dtype=np.float64).reshape(2, 3)))
    np.save(os.path.join(OUT, "f8_bigendian.npy"), np.arange(3, dtype=">f8"))
    nan = np.zeros((2, 3), dtype=np.float32)
    nan[1, 2] = np.nan
    np.save(os.path.join(OUT, "f32_nan.npy"), nan)
    # 31 dims: a 182-byte header (0xB6), which xtensor 0.24.3 alone cannot read.
    np.save(os.path.join(OUT, "f64_longheader.npy"), np.array([0.5, -1.5]).reshape((1,) * 30 + (2,)))
    for version in [(2, 0), (3, 0)]:
        with open(os.path.join(OUT, "f32_v%d.npy" % version[0]), "wb") as f:
            np.lib.format.write_array(f, a, version=version)


if __name__ == "__main__":
    main()
