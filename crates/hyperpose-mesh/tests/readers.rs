//! The PLY and OBJ readers against files written by trimesh, plyfile and by hand
//! (`scripts/mesh-fixtures.py` says which wrote which), and against broken files, each of which
//! must give one line naming the file and the problem.

use std::path::{Path, PathBuf};

use hyperpose_mesh::{obj::read_obj, ply::read_ply, read_mesh, Mesh, MeshError};

fn data(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests").join("data").join(name)
}

fn read(name: &str) -> Mesh {
    read_mesh(&data(name)).unwrap_or_else(|e| panic!("{e}"))
}

fn write(dir: &Path, name: &str, contents: impl AsRef<[u8]>) -> PathBuf {
    let path = dir.join(name);
    std::fs::write(&path, contents).unwrap();
    path
}

/// The error of a read that must fail, checked to be one line that names the file.
fn error(result: Result<Mesh, MeshError>, file: &str) -> String {
    let message = match result {
        Ok(_) => panic!("reading {file} should have failed"),
        Err(e) => e.to_string(),
    };
    eprintln!("{message}"); // shown with --nocapture, to read the messages users get
    assert!(!message.contains('\n'), "not one line: {message}");
    assert!(message.contains(file), "does not name {file}: {message}");
    message
}

fn assert_has(message: &str, part: &str) {
    assert!(message.contains(part), "expected '{part}' in: {message}");
}

fn close(a: [f32; 3], b: [f32; 3], tol: f32) -> bool {
    a.iter().zip(b).all(|(x, y)| (x - y).abs() <= tol)
}

const RED: [f32; 3] = [1.0, 0.0, 0.0];
const GREEN: [f32; 3] = [0.0, 1.0, 0.0];
const BLUE: [f32; 3] = [0.0, 0.0, 1.0];
const WHITE: [f32; 3] = [1.0, 1.0, 1.0];

// ---------------------------------------------------------------------------------------------
// Fixtures

#[test]
fn trimesh_binary_ply_box_with_vertex_colours() {
    let m = read("box_trimesh.ply");
    assert_eq!((m.positions.len(), m.triangles.len()), (8, 12));
    assert_eq!(m.positions[0], [-1.0, -1.0, -1.0]);
    assert_eq!(m.positions[7], [1.0, 1.0, 1.0]);
    let colors = m.colors.as_ref().unwrap();
    assert_eq!(colors[0], RED);
    assert_eq!(colors[2], BLUE);
    assert!(close(colors[6], [128.0 / 255.0; 3], 1e-6), "{:?}", colors[6]);
    assert!(m.normals.is_none() && m.uvs.is_none() && m.materials.is_empty() && m.triangle_materials.is_none());
    assert!((m.area() - 24.0).abs() < 1e-9);
    assert!(m.has_color());
}

#[test]
fn trimesh_face_colours_become_materials() {
    let m = read("box_faces_trimesh.ply");
    assert_eq!((m.positions.len(), m.triangles.len()), (8, 12));
    assert_eq!(m.materials.len(), 2);
    let tm = m.triangle_materials.as_ref().unwrap();
    assert_eq!(tm.len(), 12);
    assert_eq!(m.materials[tm[0] as usize].diffuse, RED);
    assert_eq!(m.materials[tm[11] as usize].diffuse, BLUE);
    assert_eq!(tm.iter().filter(|&&t| t == tm[0]).count(), 6);
    assert_eq!(m.color_at(0, [1.0 / 3.0; 3]), RED);
    assert_eq!(m.color_at(8, [1.0 / 3.0; 3]), BLUE);
    assert!(m.has_color());
}

#[test]
fn plyfile_pyramids_ascii_big_and_little_endian_agree() {
    let ascii = read("pyramid_ascii.ply");
    let be = read("pyramid_be.ply"); // `vertex_index`, `list uchar uint`
    let le = read("pyramid_le.ply"); // double x y z, float colours, texture_u texture_v
    for m in [&ascii, &be, &le] {
        assert_eq!((m.positions.len(), m.triangles.len()), (5, 6));
        // The quad base comes first, fanned from its first corner.
        assert_eq!(&m.triangles[..3], &[[0, 3, 2], [0, 2, 1], [0, 1, 4]]);
        assert_eq!(m.positions[4], [0.0, 0.0, 1.5]);
        let colors = m.colors.as_ref().unwrap();
        assert!(close(colors[1], GREEN, 1e-6) && close(colors[3], [1.0, 1.0, 0.0], 1e-6), "{colors:?}");
        let uvs = m.uvs.as_ref().unwrap();
        assert_eq!(uvs[2], [1.0, 1.0]);
        assert_eq!(uvs[4], [0.5, 0.5]);
        let n = m.normals.as_ref().unwrap()[4];
        assert!(close(n, [0.0, 0.0, 1.0], 1e-6), "{n:?}");
        assert!(m.materials.is_empty());
    }
    assert_eq!(ascii.positions, be.positions);
    assert_eq!(ascii.positions, le.positions);
    assert_eq!(ascii.triangles, be.triangles);
    assert_eq!(ascii.triangles, le.triangles);
    assert_eq!(ascii.uvs, be.uvs);
    assert_eq!(ascii.colors, be.colors);
    assert_eq!(ascii.normals, be.normals);
}

#[test]
fn trimesh_obj_box_has_the_ply_box_vertices_and_colours() {
    let obj = read("box_trimesh.obj");
    let ply = read("box_trimesh.ply");
    assert_eq!((obj.positions.len(), obj.triangles.len()), (8, 12));
    assert!(obj.materials.is_empty() && obj.triangle_materials.is_none() && obj.uvs.is_none());
    let colors = obj.colors.as_ref().unwrap();
    // tobj numbers vertices in the order the faces use them: compare as sets.
    for (p, c) in ply.positions.iter().zip(ply.colors.as_ref().unwrap()) {
        let k = obj.positions.iter().position(|q| q == p).unwrap_or_else(|| panic!("{p:?} missing"));
        assert!(close(colors[k], *c, 1e-6), "{p:?}: {:?} vs {c:?}", colors[k]);
    }
    assert!((obj.area() - 24.0).abs() < 1e-9);
}

#[test]
fn hand_written_obj_with_two_materials() {
    let m = read("two_materials.obj");
    // Each group gets its own vertices in tobj: 2 quads of 4.
    assert_eq!((m.positions.len(), m.triangles.len()), (8, 4));
    let names: Vec<&str> = m.materials.iter().map(|m| m.name.as_str()).collect();
    assert_eq!(names, ["red", "blue"]);
    assert_eq!(m.materials[0].diffuse, RED);
    assert_eq!(m.materials[1].diffuse, BLUE);
    assert_eq!(m.triangle_materials.as_deref(), Some(&[0, 0, 1, 1][..]));
    assert_eq!(m.color_at(0, [1.0 / 3.0; 3]), RED);
    assert_eq!(m.color_at(3, [1.0 / 3.0; 3]), BLUE);
    // Every triangle of the right square lies at x >= 1.
    assert!(m.corners(2).iter().all(|c| c.x >= 1.0));
    assert!(m.has_color());
}

/// The unit square with tex.png's quadrants (top-left red, top-right green, bottom-left blue,
/// bottom-right white): triangle 0 is (0,0) (1,0) (1,1), triangle 1 is (0,0) (1,1) (0,1).
fn check_textured_square(m: &Mesh) {
    assert_eq!((m.positions.len(), m.triangles.len()), (4, 2));
    assert_eq!(m.materials.len(), 1);
    let tex = m.materials[0].texture.as_ref().expect("a texture");
    assert_eq!(tex.dimensions(), (4, 4));
    assert_eq!(m.color_at(1, [0.25, 0.25, 0.5]), RED); // at (0.25, 0.75)
    assert_eq!(m.color_at(0, [0.25, 0.5, 0.25]), WHITE); // at (0.75, 0.25)
    assert_eq!(m.color_at(0, [0.7, 0.2, 0.1]), BLUE); // at (0.3, 0.1)
    assert_eq!(m.color_at(1, [0.1, 0.7, 0.2]), GREEN); // at (0.7, 0.9)
    assert!(m.has_color());
}

#[test]
fn hand_written_obj_with_a_diffuse_texture() {
    let m = read("textured.obj");
    check_textured_square(&m);
    assert_eq!(m.materials[0].name, "checker");
    assert_eq!(m.triangle_materials.as_deref(), Some(&[0, 0][..]));
    assert!(m.normals.as_ref().unwrap().iter().all(|n| *n == [0.0, 0.0, 1.0]));
    assert_eq!(m.uvs.as_ref().unwrap().len(), 4);
}

#[test]
fn bop_style_ply_with_a_texture_file() {
    let m = read("textured_bop.ply");
    check_textured_square(&m);
    assert_eq!(m.materials[0].name, "tex.png");
    assert!(m.triangle_materials.is_none());
    assert_eq!(m.uvs.as_ref().unwrap()[2], [1.0, 1.0]);
}

#[test]
fn meshlab_per_face_texcoords_duplicate_the_shared_corners() {
    let m = read("textured_meshlab.ply");
    // Corners 0 and 2 have two texture coordinates each: 4 + 2 vertices.
    assert_eq!((m.positions.len(), m.triangles.len()), (6, 2));
    assert_eq!(m.materials.len(), 1);
    let uvs = m.uvs.as_ref().unwrap();
    for t in 0..2 {
        for &i in &m.triangles[t] {
            let p = m.positions[i as usize];
            let expected = [(t as f32 + p[0] as f32) / 2.0, p[1] as f32];
            assert_eq!(uvs[i as usize], expected, "triangle {t}");
        }
    }
    // Triangle 0 maps onto the texture's left half, triangle 1 onto its right half.
    assert_eq!(m.color_at(0, [0.25, 0.5, 0.25]), BLUE); // (0.75, 0.25) → uv (0.375, 0.25)
    assert_eq!(m.color_at(1, [0.25, 0.25, 0.5]), GREEN); // (0.25, 0.75) → uv (0.625, 0.75)
    assert!((m.area() - 1.0).abs() < 1e-12);
}

// ---------------------------------------------------------------------------------------------
// Variants written in the test

#[test]
fn ply_type_spellings_other_elements_and_polygon_fans() {
    let dir = tempfile::tempdir().unwrap();
    let text = "ply\r\nformat ascii 1.0\r\ncomment by hand\r\nobj_info spellings\r\nelement vertex 6\r\n\
        property float32 x\r\nproperty float64 y\r\nproperty int16 z\r\nproperty uint8 red\r\n\
        property uint8 green\r\nproperty uint8 blue\r\nproperty uint8 alpha\r\nproperty float32 u\r\n\
        property float32 v\r\nproperty int32 quality\r\n\
        element face 1\r\nproperty list uint8 int32 vertex_indices\r\nelement edge 2\r\nproperty int vertex1\r\n\
        property int vertex2\r\nend_header\r\n\
        1 0 0 255 0 0 255 1 0 7\r\n0.5 0.866025 0 0 255 0 255 0 1 7\r\n-0.5 0.866025 0 0 0 255 255 0 0 7\r\n\
        -1 0 0 51 102 153 255 0 0 7\r\n-0.5 -0.866025 0 0 0 0 0 0 0 7\r\n0.5 -0.866025 0 0 0 0 0 0 0 7\r\n\
        6 0 1 2 3 4 5\r\n0 1\r\n1 2\r\n";
    let path = write(dir.path(), "spellings.ply", text);
    let m = read_mesh(&path).unwrap();
    assert_eq!((m.positions.len(), m.triangles.len()), (6, 4));
    assert_eq!(m.triangles, [[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 5]]);
    assert_eq!(m.positions[3], [-1.0, 0.0, 0.0]);
    assert!(close(m.colors.as_ref().unwrap()[3], [0.2, 0.4, 0.6], 1e-6));
    assert_eq!(m.uvs.as_ref().unwrap()[1], [0.0, 1.0]);
}

#[test]
fn ply_face_colours_with_a_texture_multiply() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::copy(data("tex.png"), dir.path().join("t.png")).unwrap();
    let text =
        "ply\nformat ascii 1.0\ncomment TextureFile t.png\nelement vertex 4\nproperty float x\nproperty float y\n\
        property float z\nproperty float s\nproperty float t\nelement face 2\nproperty list uchar int vertex_index\n\
        property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n\
        0 0 0 0 0\n1 0 0 1 0\n1 1 0 1 1\n0 1 0 0 1\n3 0 1 2 255 255 255\n3 0 2 3 255 0 0\n";
    let m = read_mesh(&write(dir.path(), "coloured.ply", text)).unwrap();
    assert_eq!(m.materials.len(), 2);
    assert!(m.materials.iter().all(|mat| mat.texture.is_some()));
    assert_eq!(m.triangle_materials.as_deref(), Some(&[0, 1][..]));
    assert_eq!(m.color_at(0, [0.25, 0.5, 0.25]), WHITE); // white texel, white face
    assert_eq!(m.color_at(1, [0.1, 0.7, 0.2]), [0.0, 0.0, 0.0]); // green texel × red face
}

#[test]
fn obj_textures_resolve_against_the_mtl_folder_and_polygons_fan() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::create_dir(dir.path().join("materials")).unwrap();
    std::fs::copy(data("tex.png"), dir.path().join("materials").join("t.png")).unwrap();
    write(&dir.path().join("materials"), "m.mtl", "newmtl a\nKd 0.5 0.5 0.5\nmap_Kd -s 1 1 1 t.png\n");
    // A pentagon with negative (relative) indices and an object without a material.
    let obj = "mtllib materials/m.mtl\nv 0 0 0\nv 1 0 0\nv 1.5 1 0\nv 0.5 1.5 0\nv -0.5 1 0\n\
        vt 0 0\nvt 1 0\nvt 1 1\nvt 0.5 1\nvt 0 1\no a\nusemtl a\nf -5/-5 -4/-4 -3/-3 -2/-2 -1/-1\n\
        o b\nusemtl none\nv 0 0 1\nv 1 0 1\nv 0 1 1\nf 6 7 8\n";
    let m = read_mesh(&write(dir.path(), "pentagon.obj", obj)).unwrap();
    assert_eq!(m.triangles.len(), 4);
    assert_eq!(m.triangles[..3], [[0, 1, 2], [0, 2, 3], [0, 3, 4]]);
    assert_eq!(m.materials.len(), 2, "{:?}", m.materials.iter().map(|m| &m.name).collect::<Vec<_>>());
    assert!(m.materials[0].texture.is_some());
    assert_eq!(m.materials[1].diffuse, WHITE);
    assert_eq!(m.triangle_materials.as_deref(), Some(&[0, 0, 0, 1][..]));
    // uv (0.4, 0.2) is in the blue quadrant, halved by Kd.
    assert_eq!(m.color_at(0, [0.6, 0.2, 0.2]), [0.0, 0.0, 0.5]);
    // The second object has no texture coordinates: they read as 0.
    assert_eq!(m.uvs.as_ref().unwrap().len(), m.positions.len());
}

#[test]
fn obj_with_two_material_libraries_on_one_line() {
    let dir = tempfile::tempdir().unwrap();
    write(dir.path(), "a.mtl", "newmtl a\nKd 1 0 0\n");
    write(dir.path(), "b.mtl", "newmtl b\nKd 0 1 0\n");
    let obj = "mtllib a.mtl b.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nusemtl b\nf 1 2 3\nusemtl a\nf 3 2 1\n";
    let m = read_mesh(&write(dir.path(), "ab.obj", obj)).unwrap();
    assert_eq!(m.materials.len(), 2);
    assert_eq!(m.color_at(0, [1.0 / 3.0; 3]), GREEN);
    assert_eq!(m.color_at(1, [1.0 / 3.0; 3]), RED);
}

#[test]
fn obj_colours_in_0_to_255_are_scaled() {
    let dir = tempfile::tempdir().unwrap();
    let obj = "v 0 0 0 255 0 0\nv 1 0 0 0 255 0\nv 0 1 0 0 0 255\nf 1 2 3\n";
    let m = read_mesh(&write(dir.path(), "c.obj", obj)).unwrap();
    assert_eq!(m.colors.as_ref().unwrap()[0], RED);
}

// ---------------------------------------------------------------------------------------------
// Broken files: one line, naming the file and the problem, never a panic

#[test]
fn missing_files_name_the_file_and_the_os_error_once() {
    let dir = tempfile::tempdir().unwrap();
    for name in ["absent.ply", "absent.obj"] {
        let path = dir.path().join(name);
        let e = read_mesh(&path).unwrap_err();
        assert!(matches!(e, MeshError::Io { .. }), "{e:?}");
        let message = e.to_string();
        assert!(message.contains(name) && !message.contains('\n'), "{message}");
        let os = std::io::Error::from(std::io::ErrorKind::NotFound);
        let os = std::fs::read(&path).err().map_or(os.to_string(), |e| e.to_string());
        assert_eq!(message.matches(&os).count(), 1, "{message}");
    }
}

#[test]
fn empty_files() {
    let dir = tempfile::tempdir().unwrap();
    assert_has(&error(read_ply(&write(dir.path(), "empty.ply", "")), "empty.ply"), "empty");
    assert_has(&error(read_obj(&write(dir.path(), "empty.obj", "")), "empty.obj"), "empty");
}

#[test]
fn not_a_ply() {
    let dir = tempfile::tempdir().unwrap();
    let e = error(read_mesh(&write(dir.path(), "cube.ply", "solid cube\nfacet normal 0 0 1\n")), "cube.ply");
    assert_has(&e, "not a PLY file");
    assert_has(&e, "solid cube");
    let e = error(read_mesh(&write(dir.path(), "bin.ply", [0u8, 159, 146, 150, 10, 1, 2])), "bin.ply");
    assert_has(&e, "not a PLY file");
}

const HEAD: &str = "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n";
const TAIL: &str = "element face 1\nproperty list uchar int vertex_indices\nend_header\n";
const DATA: &str = "0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n";

#[test]
fn unknown_format_line() {
    let dir = tempfile::tempdir().unwrap();
    let text = format!("{}{TAIL}{DATA}", HEAD.replace("ascii", "binary_middle_endian"));
    let e = error(read_mesh(&write(dir.path(), "middle.ply", text)), "middle.ply");
    assert_has(&e, "unknown format line");
    assert_has(&e, "binary_middle_endian");
    assert_has(&e, "header line 2");
}

#[test]
fn unknown_property_type() {
    let dir = tempfile::tempdir().unwrap();
    let text = format!("{}{TAIL}{DATA}", HEAD.replace("float y", "float128 y"));
    let e = error(read_mesh(&write(dir.path(), "wide.ply", text)), "wide.ply");
    assert_has(&e, "unknown property type 'float128'");
    assert_has(&e, "header line 5");
    let text = format!("{HEAD}{}{DATA}", TAIL.replace("uchar int", "uchar bigint"));
    let e = error(read_mesh(&write(dir.path(), "list.ply", text)), "list.ply");
    assert_has(&e, "unknown property type 'bigint'");
}

#[test]
fn other_header_problems() {
    let dir = tempfile::tempdir().unwrap();
    let cases = [
        ("noend.ply", format!("{HEAD}element face 1\n"), "no 'end_header'"),
        ("noformat.ply", format!("{}{TAIL}{DATA}", HEAD.replace("format ascii 1.0\n", "")), "no 'format' line"),
        ("garbage.ply", format!("{HEAD}colour red\n{TAIL}{DATA}"), "header line 7 \"colour red\""),
        ("novertex.ply", "ply\nformat ascii 1.0\nelement face 0\nend_header\n".into(), "no 'vertex' element"),
        ("noz.ply", format!("{}{TAIL}0 0\n1 0\n0 1\n3 0 1 2\n", HEAD.replace("property float z\n", "")), "'z'"),
        ("cloud.ply", format!("{HEAD}end_header\n0 0 0\n1 0 0\n0 1 0\n"), "has no faces"),
        ("floatidx.ply", format!("{HEAD}{}{DATA}", TAIL.replace("uchar int", "uchar float")), "not a list of integers"),
    ];
    for (name, text, part) in cases {
        assert_has(&error(read_mesh(&write(dir.path(), name, text)), name), part);
    }
}

#[test]
fn truncated_binary_ply() {
    let dir = tempfile::tempdir().unwrap();
    let bytes = std::fs::read(data("box_trimesh.ply")).unwrap();
    let header = bytes.windows(11).position(|w| w == b"end_header\n").unwrap() + 11;
    // Cut inside the vertices: the header's sizes say the file is too short.
    let e = error(read_mesh(&write(dir.path(), "cut.ply", &bytes[..header + 40])), "cut.ply");
    assert_has(&e, "truncated");
    assert_has(&e, "8 'vertex' and 12 'face'");
    assert_has(&e, "only 40 bytes");
    // Cut inside the faces (their lists make the size unknown up front): ply-rs-bw finds the end.
    let e = error(read_mesh(&write(dir.path(), "cut2.ply", &bytes[..bytes.len() - 20])), "cut2.ply");
    assert_has(&e, "truncated");
    assert_has(&e, "12 'face' elements");
    // Big endian too, cut right after the header.
    let bytes = std::fs::read(data("pyramid_be.ply")).unwrap();
    let header = bytes.windows(11).position(|w| w == b"end_header\n").unwrap() + 11;
    let e = error(read_mesh(&write(dir.path(), "cut3.ply", &bytes[..header])), "cut3.ply");
    assert_has(&e, "truncated");
}

#[test]
fn truncated_and_malformed_ascii_ply() {
    let dir = tempfile::tempdir().unwrap();
    let e = error(read_mesh(&write(dir.path(), "short.ply", format!("{HEAD}{TAIL}0 0 0\n1 0 0\n"))), "short.ply");
    assert_has(&e, "truncated");
    assert_has(&e, "3 'vertex'");
    let e = error(
        read_mesh(&write(dir.path(), "word.ply", format!("{HEAD}{TAIL}0 0 0\n1 zero 0\n0 1 0\n3 0 1 2\n"))),
        "word.ply",
    );
    assert_has(&e, "line 11");
    assert_has(&e, "'zero' is not a number");
    let e =
        error(read_mesh(&write(dir.path(), "few.ply", format!("{HEAD}{TAIL}0 0 0\n1 0\n0 1 0\n3 0 1 2\n"))), "few.ply");
    assert_has(&e, "expected 3 values (x y z), found 2");
}

#[test]
fn faces_past_the_vertices() {
    let dir = tempfile::tempdir().unwrap();
    let e = error(
        read_mesh(&write(dir.path(), "past.ply", format!("{HEAD}{TAIL}0 0 0\n1 0 0\n0 1 0\n3 0 1 99\n"))),
        "past.ply",
    );
    assert_has(&e, "face 0 uses vertex 99, but the file has only 3 vertices");
    let e = error(
        read_mesh(&write(dir.path(), "neg.ply", format!("{HEAD}{TAIL}0 0 0\n1 0 0\n0 1 0\n3 0 -1 2\n"))),
        "neg.ply",
    );
    assert_has(&e, "uses vertex -1");
    let e =
        error(read_mesh(&write(dir.path(), "two.ply", format!("{HEAD}{TAIL}0 0 0\n1 0 0\n0 1 0\n2 0 1\n"))), "two.ply");
    assert_has(&e, "face 0 has 2 corners");
    let e =
        error(read_mesh(&write(dir.path(), "past.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\nf 1 2 99\n")), "past.obj");
    assert_has(&e, "line 5");
    assert_has(&e, "uses vertex 99, but the file has only 3 vertices");
    let e = error(read_mesh(&write(dir.path(), "zero.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n")), "zero.obj");
    assert_has(&e, "uses vertex 0");
    assert_has(&e, "start at 1");
    // A relative texture index before the first one overflows inside tobj (a panic in debug
    // builds): still one line, naming the face.
    let obj = "v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf 1/-5 2/1 3/1\n";
    let e = error(read_mesh(&write(dir.path(), "rel.obj", obj)), "rel.obj");
    assert_has(&e, "line 5");
    assert_has(&e, "uses texture coordinate -5, but the file has only 1 texture coordinate");
}

#[test]
fn non_finite_coordinates() {
    let dir = tempfile::tempdir().unwrap();
    // A binary PLY can hold a NaN; read_mesh's validation names the vertex.
    let mut bytes = b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nproperty float y\n\
        property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
        .to_vec();
    for v in [0.0f32, 0.0, 0.0, 1.0, f32::NAN, 0.0, 0.0, 1.0, 0.0] {
        bytes.extend(v.to_le_bytes());
    }
    bytes.push(3);
    for i in [0i32, 1, 2] {
        bytes.extend(i.to_le_bytes());
    }
    assert!(read_ply(&write(dir.path(), "nan.ply", &bytes)).is_ok(), "the reader leaves NaN to validation");
    let e = error(read_mesh(&dir.path().join("nan.ply")), "nan.ply");
    assert_has(&e, "vertex 1 has a coordinate that is not finite");
    // ASCII PLY has no spelling for NaN: the line is rejected and quoted.
    let e = error(
        read_mesh(&write(dir.path(), "inf.ply", format!("{HEAD}{TAIL}0 0 0\n1 0 inf\n0 1 0\n3 0 1 2\n"))),
        "inf.ply",
    );
    assert_has(&e, "'inf' is not a finite number");
    let e = error(read_mesh(&write(dir.path(), "nan.obj", "v 0 0 0\nv NaN 0 0\nv 0 1 0\nf 1 2 3\n")), "nan.obj");
    assert_has(&e, "vertex 1 has a coordinate that is not finite");
    let e = error(read_mesh(&write(dir.path(), "inf.obj", "v 0 0 0\nv 1 0 0\nv 0 inf 0\nf 1 2 3\n")), "inf.obj");
    assert_has(&e, "vertex 2 has a coordinate that is not finite");
}

#[test]
fn obj_without_faces_and_malformed_lines() {
    let dir = tempfile::tempdir().unwrap();
    let e = error(read_mesh(&write(dir.path(), "cloud.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\n")), "cloud.obj");
    assert_has(&e, "has no faces");
    let e = error(read_mesh(&write(dir.path(), "lines.obj", "v 0 0 0\nv 1 0 0\nl 1 2\n")), "lines.obj");
    assert_has(&e, "has no faces");
    let e = error(read_mesh(&write(dir.path(), "badv.obj", "v 0 0 0\nv 1 x 0\nv 0 1 0\nf 1 2 3\n")), "badv.obj");
    assert_has(&e, "line 2");
    assert_has(&e, "'v 1 x 0'");
    let e = error(read_mesh(&write(dir.path(), "badf.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 three\n")), "badf.obj");
    assert_has(&e, "line 4");
    assert_has(&e, "'f'");
}

#[test]
fn missing_textures_and_material_libraries() {
    let dir = tempfile::tempdir().unwrap();
    // textured_bop.ply is binary: rename the texture in its header bytes (same length).
    let bytes = std::fs::read(data("textured_bop.ply")).unwrap();
    let at = bytes.windows(19).position(|w| w == b"TextureFile tex.png").unwrap() + 12;
    let mut renamed = bytes.clone();
    renamed[at..at + 7].copy_from_slice(b"nil.png");
    let e = error(read_mesh(&write(dir.path(), "bop.ply", renamed)), "bop.ply");
    assert_has(&e, "nil.png");
    assert_has(&e, "TextureFile");

    write(dir.path(), "m.mtl", "newmtl a\nKd 1 1 1\nmap_Kd missing.png\n");
    let obj = "mtllib m.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nusemtl a\nf 1/1 2/1 3/1\n";
    let e = error(read_mesh(&write(dir.path(), "tex.obj", obj)), "tex.obj");
    assert_has(&e, "missing.png");
    assert_has(&e, "map_Kd");

    let obj = "mtllib gone.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nusemtl a\nf 1 2 3\n";
    let e = error(read_mesh(&write(dir.path(), "nomtl.obj", obj)), "nomtl.obj");
    assert_has(&e, "gone.mtl");
    assert_has(&e, "material library");

    write(dir.path(), "bad.mtl", "newmtl\nKd 1 1 1\n");
    let obj = "mtllib bad.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n";
    let e = error(read_mesh(&write(dir.path(), "badmtl.obj", obj)), "badmtl.obj");
    assert_has(&e, "bad.mtl");
}

#[test]
fn per_face_texcoords_must_match_the_corners() {
    let dir = tempfile::tempdir().unwrap();
    let text = format!(
        "{HEAD}element face 1\nproperty list uchar int vertex_indices\nproperty list uchar float texcoord\n\
         end_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2 4 0 0 1 0\n"
    );
    let e = error(read_mesh(&write(dir.path(), "tc.ply", text)), "tc.ply");
    assert_has(&e, "face 0 has 3 corners but 4 texture coordinate values (expected 6)");
}
