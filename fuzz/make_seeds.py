#!/usr/bin/env python3
"""Writes the starting corpora of the fuzz targets into fuzz/seeds/<target>/.

Small valid inputs let libFuzzer reach past the first format checks at once. The .mat
writer mirrors the one in crates/hyperpose-data/tests/pascal3d.rs (MATLAB level 5, plain
and zlib-compressed elements). Needs numpy (for .npy/.npz); run from anywhere.
"""
import io
import os
import shutil
import struct
import zipfile
import zlib

import numpy as np

ROOT = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(ROOT)
SEEDS = os.path.join(ROOT, "seeds")


def put(target, name, data):
    d = os.path.join(SEEDS, target)
    os.makedirs(d, exist_ok=True)
    with open(os.path.join(d, name), "wb") as f:
        f.write(data)


# ---- MATLAB level 5 ----
MI_INT8, MI_UINT8, MI_UINT16, MI_INT32, MI_UINT32, MI_DOUBLE = 1, 2, 4, 5, 6, 9
MI_MATRIX, MI_COMPRESSED, MI_UTF8 = 14, 15, 16
MX_STRUCT, MX_CHAR, MX_DOUBLE = 2, 4, 6


def element(ty, data):
    if 0 < len(data) <= 4:
        out = struct.pack("<HH", ty, len(data)) + data
        return out + b"\0" * (8 - len(out))
    out = struct.pack("<II", ty, len(data)) + data
    return out + b"\0" * (-len(out) % 8)


def matrix(cls, dims, name, body):
    m = element(MI_UINT32, struct.pack("<II", cls, 0))
    m += element(MI_INT32, b"".join(struct.pack("<i", d) for d in dims))
    m += struct.pack("<II", MI_INT8, 0) if not name else element(MI_INT8, name.encode())
    return element(MI_MATRIX, m + body)


def double(name, values):
    return matrix(MX_DOUBLE, [1, len(values)], name, element(MI_DOUBLE, b"".join(struct.pack("<d", v) for v in values)))


def double_as_u8(name, v):
    return matrix(MX_DOUBLE, [1, 1], name, element(MI_UINT8, bytes([v])))


def chars(name, s, utf16=False):
    if utf16:
        return matrix(MX_CHAR, [1, len(s)], name, element(MI_UINT16, s.encode("utf-16-le")))
    return matrix(MX_CHAR, [1, len(s)], name, element(MI_UTF8, s.encode()))


def structure(name, fields, elements):
    body = element(MI_INT32, struct.pack("<i", 32))
    body += element(MI_INT8, b"".join(f.encode().ljust(32, b"\0") for f in fields))
    for e in elements:
        body += b"".join(e)
    return matrix(MX_STRUCT, [1, len(elements)], name, body)


def compressed(b):
    data = zlib.compress(b)
    return struct.pack("<II", MI_COMPRESSED, len(data)) + data


def mat_file(elements):
    text = b"MATLAB 5.0 MAT-file, Platform: GLNXA64, Created on: Mon Jan  1 00:00:00 2024".ljust(116, b" ")
    return text + b"\0" * 8 + struct.pack("<H", 0x0100) + b"IM" + b"".join(elements)


def record(compress, utf16=False):
    vp = structure("", ["azimuth", "elevation", "theta", "distance", "azimuth_coarse"],
                   [[double("", [30.0]), double("", [10.0]), double("", [-5.0]), double("", [4.0]), double("", [30.0])]])
    obj = [chars("", "car", utf16), double("", [11.0, 21.0, 50.0, 40.0]), double_as_u8("", 0),
           double_as_u8("", 0), double_as_u8("", 0), vp]
    objects = structure("", ["class", "bbox", "truncated", "occluded", "difficult", "viewpoint"], [obj, obj])
    rec = structure("record", ["filename", "objects"], [[chars("", "2008_000001.jpg", utf16), objects]])
    other = double("version", [1.1])
    return mat_file([compressed(other), compressed(rec)] if compress else [other, rec])


put("mat", "plain.mat", record(False))
put("mat", "compressed.mat", record(True))
put("mat", "utf16.mat", record(False, utf16=True))
put("mat", "no_record.mat", mat_file([double("version", [1.1])]))

# ---- .npy / .npz (first byte: even = bare .npy, odd = zip archive) ----
rot = np.tile(np.eye(3, dtype=np.float32), (2, 3, 1, 1))
for dtype in (np.float32, np.float64):
    b = io.BytesIO()
    np.save(b, rot.astype(dtype))
    put("npy", f"rot_{np.dtype(dtype).name}.npy", b"\0" + b.getvalue())
for name, comp in (("stored", zipfile.ZIP_STORED), ("deflated", zipfile.ZIP_DEFLATED)):
    b = io.BytesIO()
    with zipfile.ZipFile(b, "w", comp) as z:
        a = io.BytesIO()
        np.save(a, rot)
        z.writestr("rotations.npy", a.getvalue())
    put("npy", f"{name}.npz", b"\1" + b.getvalue())
with open(os.path.join(REPO, "crates/hyperpose-data/tests/data/numpy_savez_compressed.npz"), "rb") as f:
    put("npy", "numpy_savez_compressed.npz", b"\1" + f.read())

# ---- TFRecord / Example ----
with open(os.path.join(REPO, "crates/hyperpose-data/tests/data/tf_written.tfrecord"), "rb") as f:
    shard = f.read()
put("tfrecord_example", "tf_written.tfrecord", shard)
# The first record's payload (a tf.train.Example), for the direct-decoding half of the target.
(n,) = struct.unpack("<Q", shard[:8])
put("tfrecord_example", "example.pb", shard[12:12 + n])

# ---- configurations ----
os.makedirs(os.path.join(SEEDS, "config"), exist_ok=True)
for name in sorted(os.listdir(os.path.join(REPO, "configs"))):
    shutil.copy(os.path.join(REPO, "configs", name), os.path.join(SEEDS, "config", name))
