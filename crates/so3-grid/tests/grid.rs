//! HopfGrid against the reference test vectors, an independent HEALPix
//! implementation, and brute-force nearest search.

// The reference test vectors are printed to 6 digits, some of them 1/√2.
#![allow(clippy::approx_constant)]

use so3_grid::{geodesic_distance, uniform_rotations, HopfGrid, Rotation3};

fn assert_rows(grid: &HopfGrid, index: usize, expected: [[f64; 3]; 3]) {
    let got = grid.row_major(index);
    for i in 0..3 {
        for j in 0..3 {
            assert!(
                (got[3 * i + j] - expected[i][j]).abs() < 5e-6,
                "level {} index {index} entry ({i},{j}): {} vs {}",
                grid.level(),
                got[3 * i + j],
                expected[i][j]
            );
        }
    }
}

#[test]
fn reference_test_vectors() {
    let l1 = HopfGrid::new(1).unwrap();
    assert_rows(&l1, 0, [[0.916667, -0.399653, 0.0], [0.282597, 0.648181, -0.707107], [0.282597, 0.648181, 0.707107]]);
    assert_rows(
        &l1,
        48,
        [[0.916667, -0.346109, 0.199826], [0.282597, 0.207788, -0.936463], [0.282597, 0.914895, 0.288282]],
    );
    assert_rows(
        &l1,
        575,
        [[-0.916667, -0.346109, -0.199826], [0.282597, -0.914895, 0.288282], [-0.282597, 0.207788, 0.936463]],
    );
    let l2 = HopfGrid::new(2).unwrap();
    assert_rows(
        &l2,
        192,
        [[0.979167, -0.196139, 0.052555], [0.143584, 0.485771, -0.862213], [0.143584, 0.851796, 0.503813]],
    );
}

#[test]
fn sums_of_absolute_entries() {
    for (level, expected) in [(0, 313.848647), (1, 2583.381115), (2, 20720.856953)] {
        let grid = HopfGrid::new(level).unwrap();
        let mut out = vec![0.0; 9 * grid.len()];
        grid.write_row_major_f64(&mut out);
        let sum: f64 = out.iter().map(|v| v.abs()).sum();
        assert!((sum - expected).abs() < 1e-5, "level {level}: {sum} vs {expected}");
    }
}

#[test]
fn sizes_and_from_size() {
    let sizes = [72, 576, 4608, 36864, 294912, 2359296, 18874368];
    for (level, &n) in sizes.iter().enumerate() {
        assert_eq!(HopfGrid::size_of_level(level as u32), n);
    }
    for level in 0..=3 {
        let g = HopfGrid::new(level).unwrap();
        assert_eq!(g.len(), sizes[level as usize]);
        assert_eq!(g.num_pixels() * g.num_tilts(), g.len());
        assert!((g.cell_volume() * g.len() as f64 - std::f64::consts::PI.powi(2)).abs() < 1e-12);
    }
    assert_eq!(HopfGrid::level_for_size(4096).unwrap(), 2);
    assert_eq!(HopfGrid::level_for_size(2_000_000).unwrap(), 5);
    assert_eq!(HopfGrid::level_for_size(1).unwrap(), 0);
    assert_eq!(HopfGrid::level_of_size(36864), Some(3));
    assert_eq!(HopfGrid::level_of_size(4096), None);
    assert_eq!(HopfGrid::from_size(36864).unwrap().len(), 36864);
    assert!(HopfGrid::new(7).is_err());
    assert!(HopfGrid::from_size(0).is_err());
    let msg = HopfGrid::new(9).unwrap_err().to_string();
    assert!(msg.contains("9") && msg.contains("0 to 6"), "{msg}");
}

#[test]
fn every_entry_is_a_rotation_and_writers_agree() {
    let grid = HopfGrid::new(2).unwrap();
    let mut f64s = vec![0.0; 9 * grid.len()];
    let mut f32s = vec![0f32; 9 * grid.len()];
    grid.write_row_major_f64(&mut f64s);
    grid.write_row_major_f32(&mut f32s);
    for (i, r) in grid.iter().enumerate() {
        let m = r.matrix();
        assert!((m.transpose() * m - nalgebra::Matrix3::identity()).abs().max() < 1e-12);
        assert!((m.determinant() - 1.0).abs() < 1e-12);
        for k in 0..9 {
            assert_eq!(f64s[9 * i + k], m[(k / 3, k % 3)]);
            assert_eq!(f32s[9 * i + k], m[(k / 3, k % 3)] as f32);
        }
    }
    let rows = grid.rotations_row_major_f32();
    assert_eq!(rows.as_flattened(), &f32s[..]);
    let par: Vec<_> = {
        use rayon::prelude::*;
        grid.par_iter().map(|(i, r)| (i, r)).collect()
    };
    assert!(par.iter().all(|(i, r)| *r == grid.rotation(*i)));
}

#[test]
fn healpix_centres_match_cdshealpix() {
    for depth in 0u8..=4 {
        let nside = 1u32 << depth;
        for p in 0..so3_grid::healpix::npix(nside as u64) {
            let v = so3_grid::healpix::pix2vec_ring(nside as u64, p);
            let (lon, lat) = cdshealpix::ring::center(nside, p);
            let w = [lat.cos() * lon.cos(), lat.cos() * lon.sin(), lat.sin()];
            let err = (0..3).map(|k| (v[k] - w[k]).abs()).fold(0.0, f64::max);
            assert!(err < 1e-12, "nside {nside} pixel {p}: {v:?} vs {w:?}");
        }
    }
}

#[test]
fn grid_is_the_product_of_pixels_and_tilts() {
    // Independent construction from the reference formula R = Rx(az)·Rz(polar)·Rx(tilt).
    let grid = HopfGrid::new(1).unwrap();
    let (npix, ntilt) = (grid.num_pixels(), grid.num_tilts());
    for t in 0..ntilt {
        for p in 0..npix {
            let v = so3_grid::healpix::pix2vec_ring(2, p as u64);
            let az = v[1].atan2(v[0]);
            let polar = v[2].acos();
            let tilt = t as f64 * 2.0 * std::f64::consts::PI / ntilt as f64;
            let r = Rotation3::from_axis_angle(&nalgebra::Vector3::x_axis(), az)
                * Rotation3::from_axis_angle(&nalgebra::Vector3::z_axis(), polar)
                * Rotation3::from_axis_angle(&nalgebra::Vector3::x_axis(), tilt);
            let g = grid.rotation(t * npix + p);
            assert!((g.matrix() - r.matrix()).abs().max() < 1e-12, "index {}", t * npix + p);
        }
    }
}

fn brute_nearest(grid: &HopfGrid, r: &Rotation3<f64>) -> (usize, f64) {
    grid.iter().enumerate().map(|(i, g)| (i, geodesic_distance(&g, r))).min_by(|a, b| a.1.total_cmp(&b.1)).unwrap()
}

#[test]
fn nearest_equals_brute_force() {
    for level in 0..=3 {
        let grid = HopfGrid::new(level).unwrap();
        for (k, r) in uniform_rotations(10 + level as u64, 300).iter().enumerate() {
            let (i, d) = grid.nearest(r);
            let (j, e) = brute_nearest(&grid, r);
            assert!((d - e).abs() < 1e-12, "level {level} query {k}: found {i} at {d}, best {j} at {e}");
        }
    }
}

#[test]
fn nearest_of_grid_points_and_poles() {
    let grid = HopfGrid::new(3).unwrap();
    for i in (0..grid.len()).step_by(997) {
        let (j, d) = grid.nearest(&grid.rotation(i));
        assert_eq!(j, i);
        assert!(d < 1e-7);
    }
    // First column on the HEALPix poles (x axis ±), where rings degenerate.
    for r in [
        Rotation3::identity(),
        Rotation3::from_axis_angle(&nalgebra::Vector3::z_axis(), std::f64::consts::PI),
        Rotation3::from_axis_angle(&nalgebra::Vector3::x_axis(), 0.3),
    ] {
        let (_, d) = grid.nearest(&r);
        let (_, e) = brute_nearest(&grid, &r);
        assert!((d - e).abs() < 1e-12);
    }
}

#[test]
fn nearest_spacing_matches_reference() {
    // Median distance from a grid point to its nearest other grid point (reference §2).
    for (level, expected_deg) in [(2u32, 14.9), (3, 7.4)] {
        let grid = HopfGrid::new(level).unwrap();
        let mut d: Vec<f64> = (0..grid.len())
            .step_by(37)
            .map(|i| {
                let r = grid.rotation(i);
                grid.iter()
                    .enumerate()
                    .filter(|(j, _)| *j != i)
                    .map(|(_, g)| geodesic_distance(&g, &r))
                    .fold(f64::INFINITY, f64::min)
                    .to_degrees()
            })
            .collect();
        d.sort_by(f64::total_cmp);
        let median = d[d.len() / 2];
        assert!((median - expected_deg).abs() < 0.15, "level {level}: median {median}");
    }
}

#[test]
fn level6_random_access_without_materialising() {
    let grid = HopfGrid::new(6).unwrap();
    assert_eq!(grid.len(), 18_874_368);
    for i in [0, 1, grid.num_pixels() - 1, grid.num_pixels(), grid.len() / 2 + 12345, grid.len() - 1] {
        let r = grid.rotation(i);
        let m = r.matrix();
        assert!((m.transpose() * m - nalgebra::Matrix3::identity()).abs().max() < 1e-12);
        let (j, d) = grid.nearest(&r);
        assert_eq!(j, i);
        assert!(d < 1e-7);
    }
    // Tilt-major order: index npix is pixel 0 turned by one tilt step about x.
    let step = 2.0 * std::f64::consts::PI / grid.num_tilts() as f64;
    let expected = grid.rotation(0) * Rotation3::from_axis_angle(&nalgebra::Vector3::x_axis(), step);
    assert!(geodesic_distance(&grid.rotation(grid.num_pixels()), &expected) < 1e-12);
}
