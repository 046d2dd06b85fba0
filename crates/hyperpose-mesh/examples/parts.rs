//! Writes the test objects of the mesh path (docs/meshes.md, docs/results.md) as real files:
//! a hexagonal nut, a square pyramid (OBJ), an L bracket, a cup with a handle and a cube with
//! one red face (PLY with face colours).
//!
//! `cargo run --release -p hyperpose-mesh --example parts -- OUT_DIR [dense]`; with `dense`,
//! also the benchmark's tori of 100 000 and 1 000 000 triangles (docs/performance.md).

use hyperpose_mesh::{primitives, write};
use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let out = PathBuf::from(std::env::args().nth(1).ok_or("usage: parts OUT_DIR")?);
    std::fs::create_dir_all(&out)?;
    write::write_ply(&primitives::hex_nut(), &out.join("nut.ply"))?;
    write::write_obj(&primitives::square_pyramid(), &out.join("pyramid.obj"))?;
    write::write_ply(&primitives::l_bracket(), &out.join("bracket.ply"))?;
    write::write_ply(&primitives::cup(), &out.join("cup.ply"))?;
    write::write_ply(&primitives::cube_with_red_face(), &out.join("cube_red.ply"))?;
    if std::env::args().nth(2).as_deref() == Some("dense") {
        write::write_ply(&primitives::torus(250, 200), &out.join("torus-100k.ply"))?;
        write::write_ply(&primitives::torus(1000, 500), &out.join("torus-1M.ply"))?;
        write::write_ply(&primitives::subdivided(&primitives::icosahedron(), 8), &out.join("icosahedron-1.3M.ply"))?;
    }
    println!("wrote nut.ply, pyramid.obj, bracket.ply, cup.ply and cube_red.ply to {}", out.display());
    Ok(())
}
