#!/usr/bin/env python3
"""Writes the mesh fixtures of crates/hyperpose-mesh/tests/data/ with the writers users have.

Run from anywhere: `python3 scripts/mesh-fixtures.py` (needs `python3 -m pip install trimesh plyfile
numpy`). The files are small (each under 2 KB) and committed, so the Rust tests need no Python.

Which tool wrote which file:

  box_trimesh.ply        trimesh, binary_little_endian: a 2x2x2 box (8 vertices, 12 triangles) with
                         per-vertex uchar red green blue alpha, the `comment https://github.com/mikedh/trimesh`
                         header BOP-converted models carry.
  box_faces_trimesh.ply  trimesh, binary_little_endian: the same box with face colours (face element
                         `vertex_indices` then uchar red green blue alpha), two colours.
  box_trimesh.obj        trimesh, OBJ: the vertex-coloured box, written as `v x y z r g b` with float colours
                         in [0, 1] and `f a b c` triangles (no MTL).
  pyramid_ascii.ply      plyfile, ascii: a square pyramid (5 vertices; a quad base and 4 triangles = 6
                         triangles) with float x y z, nx ny nz, uchar red green blue, float s t,
                         `list uchar int vertex_indices`.
  pyramid_be.ply         plyfile, binary_big_endian: the same pyramid, same properties, with the
                         `vertex_index` spelling and `list uchar uint`.
  pyramid_le.ply         plyfile, binary_little_endian: the same pyramid with double x y z, float red
                         green blue in [0, 1], texture_u texture_v, `list uchar uint vertex_indices`.
  textured_bop.ply       plyfile, binary_little_endian, BOP style: a unit square (4 vertices, 2 triangles)
                         with per-vertex texture_u texture_v and `comment TextureFile tex.png`.
  textured_meshlab.ply   plyfile, ascii, MeshLab style: the same square with per-face `list uchar float
                         texcoord` (6 floats per triangle, different at the shared corners) and
                         `comment TextureFile tex.png`.
  two_materials.obj/.mtl this script, by hand: a 2x1 rectangle of two quads, `usemtl red` (Kd 1 0 0) and
                         `usemtl blue` (Kd 0 0 1).
  textured.obj/.mtl      this script, by hand: the unit square with vt/vn, `usemtl checker`, MTL with
                         `map_Kd tex.png`.
  tex.png                this script (zlib + struct, no imaging library): 4x4 RGB, quadrants top-left red,
                         top-right green, bottom-left blue, bottom-right white.
"""

import struct
import zlib
from pathlib import Path

import numpy as np
import plyfile
import trimesh

OUT = Path(__file__).resolve().parent.parent / "crates" / "hyperpose-mesh" / "tests" / "data"


def write_png(path, pixels):
    """A minimal 8-bit RGB PNG of `pixels` (rows of (r, g, b)), so the script needs no Pillow."""

    def chunk(tag, data):
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    h, w = len(pixels), len(pixels[0])
    raw = b"".join(b"\x00" + bytes(c for px in row for c in px) for row in pixels)
    png = b"\x89PNG\r\n\x1a\n"
    png += chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
    png += chunk(b"IDAT", zlib.compress(raw))
    png += chunk(b"IEND", b"")
    path.write_bytes(png)


def texture():
    red, green, blue, white = (255, 0, 0), (0, 255, 0), (0, 0, 255), (255, 255, 255)
    top = [red, red, green, green]
    bottom = [blue, blue, white, white]
    write_png(OUT / "tex.png", [top, top, bottom, bottom])


BOX_COLORS = np.array(
    [
        [255, 0, 0, 255],
        [0, 255, 0, 255],
        [0, 0, 255, 255],
        [255, 255, 0, 255],
        [0, 255, 255, 255],
        [255, 0, 255, 255],
        [128, 128, 128, 255],
        [255, 255, 255, 255],
    ],
    dtype=np.uint8,
)


def trimesh_files():
    box = trimesh.creation.box(extents=(2.0, 2.0, 2.0))
    box.visual.vertex_colors = BOX_COLORS
    box.export(OUT / "box_trimesh.ply")  # trimesh's default PLY encoding is binary little endian
    box.export(OUT / "box_trimesh.obj")

    faces = trimesh.creation.box(extents=(2.0, 2.0, 2.0))
    colors = np.zeros((12, 4), dtype=np.uint8)
    colors[:, 3] = 255
    colors[:6, 0] = 255  # the first six triangles red, the rest blue
    colors[6:, 2] = 255
    faces.visual.face_colors = colors
    faces.export(OUT / "box_faces_trimesh.ply")


# The pyramid: base corners at z = 0, apex at z = 1.5; every coordinate is exact in float32, so the
# float and double files hold the same positions.
PYR_POS = [(-1.0, -1.0, 0.0), (1.0, -1.0, 0.0), (1.0, 1.0, 0.0), (-1.0, 1.0, 0.0), (0.0, 0.0, 1.5)]
PYR_RGB = [(255, 0, 0), (0, 255, 0), (0, 0, 255), (255, 255, 0), (255, 255, 255)]
PYR_UV = [(0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0), (0.5, 0.5)]
PYR_FACES = [[0, 3, 2, 1], [0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]]  # the quad base first


def pyramid_normals():
    n = np.array(PYR_POS) - np.array([0.0, 0.0, 0.5])
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def pyramid(path, *, text, byte_order, coord="f4", colour="u1", uv=("s", "t"), faces="vertex_indices", val="i4"):
    nrm = pyramid_normals()
    dtype = [("x", coord), ("y", coord), ("z", coord), ("nx", "f4"), ("ny", "f4"), ("nz", "f4")]
    dtype += [("red", colour), ("green", colour), ("blue", colour), (uv[0], "f4"), (uv[1], "f4")]
    rows = []
    for p, n, c, t in zip(PYR_POS, nrm, PYR_RGB, PYR_UV):
        c = c if colour == "u1" else tuple(v / 255.0 for v in c)
        rows.append((*p, *n, *c, *t))
    vertex = plyfile.PlyElement.describe(np.array(rows, dtype=dtype), "vertex")
    f = np.empty(len(PYR_FACES), dtype=[(faces, "O")])
    f[faces] = [np.array(face) for face in PYR_FACES]
    face = plyfile.PlyElement.describe(f, "face", len_types={faces: "u1"}, val_types={faces: val})
    plyfile.PlyData([vertex, face], text=text, byte_order=byte_order).write(str(path))


SQUARE = [(0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (1.0, 1.0, 0.0), (0.0, 1.0, 0.0)]
SQUARE_TRIS = [[0, 1, 2], [0, 2, 3]]


def textured_plys():
    dtype = [("x", "f4"), ("y", "f4"), ("z", "f4"), ("texture_u", "f4"), ("texture_v", "f4")]
    v = np.array([(*p, p[0], p[1]) for p in SQUARE], dtype=dtype)
    f = np.empty(2, dtype=[("vertex_indices", "O")])
    f["vertex_indices"] = [np.array(t) for t in SQUARE_TRIS]
    elements = [
        plyfile.PlyElement.describe(v, "vertex"),
        plyfile.PlyElement.describe(f, "face", len_types={"vertex_indices": "u1"}, val_types={"vertex_indices": "i4"}),
    ]
    plyfile.PlyData(elements, text=False, byte_order="<", comments=["TextureFile tex.png"]).write(
        str(OUT / "textured_bop.ply")
    )

    # MeshLab: texture coordinates per face corner; triangle 0 maps onto the texture's left half and
    # triangle 1 onto its right half, so the shared corners 0 and 2 have two texture coordinates each.
    v = np.array(SQUARE, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    f = np.empty(2, dtype=[("vertex_indices", "O"), ("texcoord", "O")])
    f["vertex_indices"] = [np.array(t) for t in SQUARE_TRIS]
    f["texcoord"] = [
        np.array([c for i in SQUARE_TRIS[0] for c in (SQUARE[i][0] / 2, SQUARE[i][1])], dtype=np.float32),
        np.array([c for i in SQUARE_TRIS[1] for c in (0.5 + SQUARE[i][0] / 2, SQUARE[i][1])], dtype=np.float32),
    ]
    elements = [
        plyfile.PlyElement.describe(v, "vertex"),
        plyfile.PlyElement.describe(
            f,
            "face",
            len_types={"vertex_indices": "u1", "texcoord": "u1"},
            val_types={"vertex_indices": "i4", "texcoord": "f4"},
        ),
    ]
    plyfile.PlyData(elements, text=True, comments=["VCGLIB generated", "TextureFile tex.png"]).write(
        str(OUT / "textured_meshlab.ply")
    )


def hand_written_objs():
    (OUT / "two_materials.mtl").write_text(
        "# two flat colours\nnewmtl red\nKd 1.0 0.0 0.0\n\nnewmtl blue\nKd 0.0 0.0 1.0\n"
    )
    (OUT / "two_materials.obj").write_text(
        "# a 2x1 rectangle: the left square red, the right one blue\n"
        "mtllib two_materials.mtl\n"
        "v 0 0 0\nv 1 0 0\nv 2 0 0\nv 0 1 0\nv 1 1 0\nv 2 1 0\n"
        "g left\nusemtl red\nf 1 2 5 4\n"
        "g right\nusemtl blue\nf 2 3 6 5\n"
    )
    (OUT / "textured.mtl").write_text("newmtl checker\nKa 1 1 1\nKd 1 1 1\nmap_Kd tex.png\n")
    (OUT / "textured.obj").write_text(
        "# the unit square, textured with tex.png\n"
        "mtllib textured.mtl\n"
        "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\n"
        "vt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\n"
        "vn 0 0 1\n"
        "usemtl checker\n"
        "f 1/1/1 2/2/1 3/3/1\nf 1/1/1 3/3/1 4/4/1\n"
    )


def main():
    OUT.mkdir(parents=True, exist_ok=True)
    texture()
    trimesh_files()
    pyramid(OUT / "pyramid_ascii.ply", text=True, byte_order="=")
    pyramid(OUT / "pyramid_be.ply", text=False, byte_order=">", faces="vertex_index", val="u4")
    pyramid(
        OUT / "pyramid_le.ply",
        text=False,
        byte_order="<",
        coord="f8",
        colour="f4",
        uv=("texture_u", "texture_v"),
        val="u4",
    )
    textured_plys()
    hand_written_objs()
    for p in sorted(OUT.iterdir()):
        size = p.stat().st_size
        assert size < 20_000, f"{p} is {size} bytes"
        print(f"{size:6d}  {p.name}")


if __name__ == "__main__":
    main()
