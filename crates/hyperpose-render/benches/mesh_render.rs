//! Render throughput at 128² (images per second on all cores, as `render --mesh` runs) for a
//! 100 000- and a 1 000 000-triangle mesh, and the symmetry search's time on both and on a
//! 1.3 M-triangle icosahedron (the grid-search path). Figures: docs/performance.md.
//!
//! `cargo bench -p hyperpose-render --bench mesh_render`

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use hyperpose_mesh::primitives;
use hyperpose_mesh::symmetry::{find_symmetry, SymmetryOptions};
use hyperpose_render::{example_rotation, MeshRenderer, RenderOptions, View};
use rayon::prelude::*;

fn meshes() -> Vec<(&'static str, hyperpose_mesh::Mesh)> {
    vec![("torus-100k", primitives::torus(250, 200)), ("torus-1M", primitives::torus(1000, 500))]
}

fn render_throughput(c: &mut Criterion) {
    let mut group = c.benchmark_group("render_128px");
    group.sample_size(10);
    let batch = 8u64;
    group.throughput(Throughput::Elements(batch));
    for (name, mesh) in meshes() {
        let renderer = MeshRenderer::new(&mesh, RenderOptions::default()).unwrap();
        let view = View::plain(128);
        group.bench_function(BenchmarkId::from_parameter(name), |b| {
            b.iter(|| {
                (0..batch)
                    .into_par_iter()
                    .map(|i| renderer.render(&example_rotation(0, name, i), &view).len())
                    .sum::<usize>()
            })
        });
    }
    group.finish();
}

fn symmetry_search(c: &mut Criterion) {
    let mut group = c.benchmark_group("symmetry");
    group.sample_size(10);
    let mut all = meshes();
    all.push(("icosahedron-1.3M", primitives::subdivided(&primitives::icosahedron(), 8)));
    for (name, mesh) in all {
        group.bench_function(BenchmarkId::from_parameter(name), |b| {
            b.iter(|| find_symmetry(&mesh, &SymmetryOptions::default()).unwrap().elements.len())
        });
    }
    group.finish();
}

criterion_group!(benches, render_throughput, symmetry_search);
criterion_main!(benches);
