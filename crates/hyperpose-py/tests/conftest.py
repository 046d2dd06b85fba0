"""Shared fixtures: the hyperpose binary of this checkout and a tiny trained run."""

import json
import os
import pathlib
import subprocess

import numpy as np
import pytest

import hyperpose

REPO = pathlib.Path(__file__).resolve().parents[3]


def hyperpose_bin() -> pathlib.Path:
    """The `hyperpose` command the Python results are compared with: $HYPERPOSE_BIN, else the
    checkout's debug or release build."""
    if "HYPERPOSE_BIN" in os.environ:
        return pathlib.Path(os.environ["HYPERPOSE_BIN"])
    for profile in ("debug", "release"):
        p = REPO / "target" / profile / "hyperpose"
        if p.is_file():
            return p
    pytest.skip("no hyperpose binary: run `cargo build -p hyperpose` or set HYPERPOSE_BIN")


def run(*args, **kw):
    """Runs the binary and fails the test with its stderr."""
    p = subprocess.run([str(hyperpose_bin()), *map(str, args)], capture_output=True, text=True, **kw)
    assert p.returncode == 0, p.stderr
    return p


@pytest.fixture(scope="session")
def tiny(tmp_path_factory):
    """A run trained for three steps on cube renders, and a folder dataset of four renders of
    the cube (annotated with its 24 symmetries) that `hyperpose eval` reads."""
    d = tmp_path_factory.mktemp("tiny")
    cfg = d / "tiny.toml"
    cfg.write_text(
        'iterations = 3\nbatch_size = 2\nimage_size = 32\nqueries = 8\nwarmup = 1\ncheckpoint_every = 0\n'
        'shapes = ["cube"]\n[model.head]\nkind = "hyper"\nhidden = 8\n'
    )
    run("train", "--quiet", "--config", cfg, "--out", d / "run")
    data = d / "data"
    run("render", "--format", "folder", "--shapes", "cube", "--train", "1", "--test", "4", "--size", "48", "--quiet", "--out", data)
    lines = [json.loads(l) for l in (data / "annotations.jsonl").read_text().splitlines() if l.strip()]
    return {"dir": d, "run": d / "run", "data": data, "annotations": lines}


def write_png(path, pixels):
    """An 8-bit RGB PNG of `pixels` [H, W, 3], written with zlib alone."""
    import struct
    import zlib

    h, w, _ = pixels.shape
    raw = b"".join(b"\x00" + pixels[y].tobytes() for y in range(h))

    def chunk(kind, data):
        body = kind + data
        return struct.pack(">I", len(data)) + body + struct.pack(">I", zlib.crc32(body) & 0xFFFFFFFF)

    header = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))


def random_rotations(n, seed=0):
    """Uniform rotations from NumPy alone (QR of Gaussian matrices), independent of the package."""
    rng = np.random.default_rng(seed)
    q, r = np.linalg.qr(rng.normal(size=(n, 3, 3)))
    q = q * np.sign(np.diagonal(r, axis1=1, axis2=2))[:, None, :]
    q[np.linalg.det(q) < 0, :, 0] *= -1
    return q


def grid_numpy(level):
    """The IPDF grid from scripts/grid_reference.py (NumPy + healpy)."""
    hp = pytest.importorskip("healpy")
    del hp
    import importlib.util

    spec = importlib.util.spec_from_file_location("grid_reference", REPO / "scripts" / "grid_reference.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.generate_healpix_grid(level)


__all__ = ["hyperpose", "run", "random_rotations", "grid_numpy", "write_png", "REPO"]
