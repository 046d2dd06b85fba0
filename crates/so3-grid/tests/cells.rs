//! The grid's cells: the parametrisation reproduces the grid, every grid rotation and every
//! sample lies in its own cell, samples are uniform (Haar) inside a cell, and the children of
//! a cell nest in it.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use so3_grid::{geodesic_distance, hopf_coordinates, hopf_rotation, uniform_rotations, HopfGrid};

#[test]
fn the_parametrisation_gives_the_grid_and_inverts() {
    let grid = HopfGrid::new(2).unwrap();
    for i in (0..grid.len()).step_by(97) {
        let r = grid.rotation(i);
        let (z, phi, t) = hopf_coordinates(&r);
        assert!(geodesic_distance(&hopf_rotation(z, phi, t), &r) < 1e-9, "index {i}");
        let (tilt, pixel) = grid.split_index(i);
        let (zc, phic) = so3_grid::healpix::pix2zphi_ring(4, pixel as u64);
        assert!((z - zc).abs() < 1e-12 && (phi - phic).abs() < 1e-9, "index {i}: pixel centre");
        assert!((t - tilt as f64 * grid.tilt_step()).abs() < 1e-9, "index {i}: tilt");
    }
    for r in uniform_rotations(3, 200) {
        let (z, phi, t) = hopf_coordinates(&r);
        assert!(geodesic_distance(&hopf_rotation(z, phi, t), &r) < 1e-9);
    }
}

#[test]
fn grid_rotations_and_their_samples_lie_in_their_own_cells() {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    for level in 0..=3 {
        let grid = HopfGrid::new(level).unwrap();
        for i in (0..grid.len()).step_by(7) {
            assert_eq!(grid.cell_of(&grid.rotation(i)), i, "level {level}: grid rotation {i}");
            let r = grid.sample_in_cell(i, &mut rng);
            assert_eq!(grid.cell_of(&r), i, "level {level}: a sample of cell {i}");
        }
    }
}

#[test]
fn every_rotation_has_one_cell_and_cells_have_equal_volumes() {
    // Uniform rotations fall into the level-1 cells in equal numbers (χ² against uniform).
    let grid = HopfGrid::new(1).unwrap();
    let n = 200_000;
    let mut counts = vec![0usize; grid.len()];
    for r in uniform_rotations(11, n) {
        counts[grid.cell_of(&r)] += 1;
    }
    let expected = n as f64 / grid.len() as f64;
    let chi2: f64 = counts.iter().map(|&c| (c as f64 - expected).powi(2) / expected).sum();
    let dof = (grid.len() - 1) as f64;
    // Mean dof, standard deviation √(2 dof): five of them is a failure.
    assert!((chi2 - dof).abs() < 5.0 * (2.0 * dof).sqrt(), "χ² {chi2:.0} for {dof} degrees of freedom");
}

#[test]
fn samples_are_uniform_inside_a_cell() {
    // A level-1 cell's samples split evenly over its eight level-2 sub-cells of the centred
    // kind (the four pixel children and, in tilt, the two halves), which a sampler biased
    // toward the pixel centre or to one side of the tilt would not.
    let coarse = HopfGrid::new(1).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    for cell in [0, 100, 200, 575] {
        let (tilt, _) = coarse.split_index(cell);
        let centre = tilt as f64 * coarse.tilt_step();
        let n = 40_000;
        let mut counts = std::collections::BTreeMap::new();
        for _ in 0..n {
            let r = coarse.sample_in_cell(cell, &mut rng);
            let (z, phi, t) = hopf_coordinates(&r);
            let pixel = cdshealpix::ring::hash(4, phi, z.asin());
            let side = ((t - centre + std::f64::consts::PI).rem_euclid(2.0 * std::f64::consts::PI)
                - std::f64::consts::PI)
                >= 0.0;
            *counts.entry((pixel, side)).or_insert(0usize) += 1;
        }
        assert_eq!(counts.len(), 8, "cell {cell}: {counts:?}");
        let expected = n as f64 / 8.0;
        let chi2: f64 = counts.values().map(|&c| (c as f64 - expected).powi(2) / expected).sum();
        // 7 degrees of freedom: P(χ² > 29) < 1e-4.
        assert!(chi2 < 29.0, "cell {cell}: χ² {chi2:.1}: {counts:?}");
    }
}

#[test]
fn children_nest_in_their_parent() {
    for level in 0..=2 {
        let grid = HopfGrid::new(level).unwrap();
        let fine = HopfGrid::new(level + 1).unwrap();
        let mut seen = vec![false; fine.len()];
        for i in 0..grid.len() {
            let (t, p) = grid.split_index(i);
            for c in grid.children(i) {
                assert!(!seen[c], "level {level}: child {c} has two parents");
                seen[c] = true;
                let (tc, pc) = fine.split_index(c);
                assert_eq!(tc / 2, t, "level {level}: tilt of child {c} of {i}");
                // The child's pixel centre lies inside the parent's pixel.
                let (z, phi) = so3_grid::healpix::pix2zphi_ring(1 << (level + 1), pc as u64);
                assert_eq!(cdshealpix::ring::hash(1 << level, phi, z.asin()) as usize, p, "level {level}: {c} of {i}");
            }
        }
        assert!(seen.iter().all(|&s| s), "level {level}: every fine cell has a parent");
    }
}
