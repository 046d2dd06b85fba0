//! Sampling from densities and the coarse-to-fine density, on analytic densities: the samples'
//! histogram over the level-2 cells matches the cell masses (a χ² test that a wrong sampler
//! fails), and coarse to fine finds the full grid's mode and mass.

use hyperpose_metrics::{coarse_to_fine, sample_grid, CoarseToFine, DensityModel, GridDensity};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use so3_grid::{geodesic_distance, hopf_coordinates, uniform_rotations, HopfGrid, Matrix3, Rotation3};

/// Two peaks of different weights and widths (angles in radians): an analytic density.
struct Peaks(Vec<(Rotation3<f64>, f64, f64)>);

impl Peaks {
    fn logit(&self, r: &Rotation3<f64>) -> f64 {
        let p: f64 = self.0.iter().map(|(c, w, s)| w * (-(geodesic_distance(r, c) / s).powi(2)).exp()).sum();
        (p + 1e-6).ln()
    }
}

impl DensityModel for Peaks {
    type Input = ();
    type Error = std::convert::Infallible;
    fn logits(&self, _: &(), rotations: &[[f32; 9]]) -> Result<Vec<f32>, Self::Error> {
        Ok(rotations
            .iter()
            .map(|r| {
                let m = Matrix3::from_row_slice(&r.map(f64::from));
                self.logit(&Rotation3::from_matrix_unchecked(m)) as f32
            })
            .collect())
    }
}

fn peaks() -> Peaks {
    let c = uniform_rotations(21, 2);
    Peaks(vec![(c[0], 1.0, 0.35), (c[1], 0.5, 0.2)])
}

/// Peaks a few degrees wide, as a trained model's on an asymmetric object.
fn sharp_peaks() -> Peaks {
    let c = uniform_rotations(22, 2);
    Peaks(vec![(c[0], 1.0, 0.08), (c[1], 0.5, 0.05)])
}

/// χ² of `counts` against `expected` (both per bin), bins with fewer than 5 expected pooled;
/// returns (χ², degrees of freedom).
fn chi2(counts: &[f64], expected: &[f64]) -> (f64, f64) {
    let (mut stat, mut bins, mut pool_c, mut pool_e) = (0.0, 0usize, 0.0, 0.0);
    for (&c, &e) in counts.iter().zip(expected) {
        if e < 5.0 {
            pool_c += c;
            pool_e += e;
        } else {
            stat += (c - e).powi(2) / e;
            bins += 1;
        }
    }
    if pool_e > 0.0 {
        stat += (pool_c - pool_e).powi(2) / pool_e.max(1.0);
        bins += 1;
    }
    (stat, bins as f64 - 1.0)
}

/// Whether χ² is within five standard deviations of its mean.
fn passes((stat, dof): (f64, f64)) -> bool {
    stat < dof + 5.0 * (2.0 * dof).sqrt()
}

fn histogram(grid: &HopfGrid, samples: &[Rotation3<f64>]) -> Vec<f64> {
    let mut counts = vec![0.0; grid.len()];
    for r in samples {
        counts[grid.cell_of(r)] += 1.0;
    }
    counts
}

#[test]
fn grid_samples_follow_the_cell_masses_and_a_wrong_sampler_fails() {
    let model = peaks();
    let grid = HopfGrid::new(2).unwrap();
    let density = GridDensity::from_logits(model.logits(&(), &grid.rotations_row_major_f32()).unwrap()).unwrap();
    let n = 100_000;
    let samples = sample_grid(&grid, &density, n, &mut ChaCha8Rng::seed_from_u64(1)).unwrap();
    let expected: Vec<f64> = density.probabilities().iter().map(|p| p * n as f64).collect();
    let good = chi2(&histogram(&grid, &samples), &expected);
    assert!(passes(good), "the sampler's χ² {good:?}");
    // Samples are not grid points: continuous inside their cells.
    assert!(samples.iter().all(|r| geodesic_distance(r, &grid.rotation(grid.cell_of(r))) > 1e-9));
    // Wrong samplers fail the same test: a slightly tempered density, and grid points of the
    // neighbouring tilt.
    let tempered: Vec<f32> = density.logits().iter().map(|l| 0.9 * l).collect();
    let tempered = GridDensity::from_logits(tempered).unwrap();
    let wrong = sample_grid(&grid, &tempered, n, &mut ChaCha8Rng::seed_from_u64(1)).unwrap();
    let bad = chi2(&histogram(&grid, &wrong), &expected);
    assert!(!passes(bad), "a tempered sampler passed: χ² {bad:?}");
    let shifted: Vec<Rotation3<f64>> = samples
        .iter()
        .map(|r| {
            let (z, phi, t) = hopf_coordinates(r);
            so3_grid::hopf_rotation(z, phi, t + grid.tilt_step())
        })
        .collect();
    let bad = chi2(&histogram(&grid, &shifted), &expected);
    assert!(!passes(bad), "samples one tilt off passed: χ² {bad:?}");
}

#[test]
fn a_sampler_refuses_a_density_of_another_grid() {
    let density = GridDensity::from_logits(vec![0.0; 72]).unwrap();
    let grid = HopfGrid::new(1).unwrap();
    let e = sample_grid(&grid, &density, 3, &mut ChaCha8Rng::seed_from_u64(0)).unwrap_err().to_string();
    assert!(e.contains("576") && e.contains("72"), "{e}");
}

#[test]
fn coarse_to_fine_finds_the_full_grids_mode_and_mass() {
    let model = sharp_peaks();
    let grid = HopfGrid::new(4).unwrap();
    let full = GridDensity::from_logits(model.logits(&(), &grid.rotations_row_major_f32()).unwrap()).unwrap();
    let sparse = coarse_to_fine(&model, &(), &CoarseToFine { level: 4, keep: 512, ..CoarseToFine::default() }).unwrap();
    assert_eq!(sparse.evaluations(), 4608 + 2 * 8 * 512, "a level scored, then 512 cells' children twice");
    // Fine cells are the full grid's cells: the same rotations, so the same logits.
    let fine = sparse.fine_cells();
    let offset = fine[0].1 - full.log_density(fine[0].0);
    let mut covered = 0.0;
    for &(i, log_density) in &fine {
        covered += full.probability(i);
        let d = log_density - full.log_density(i) - offset;
        assert!(d.abs() < 1e-5, "cell {i}: {log_density} vs {} (offset {offset})", full.log_density(i));
    }
    eprintln!(
        "normaliser off by {offset:.4}, fine cells hold {covered:.4} of the mass, {} evaluations",
        sparse.evaluations()
    );
    // The normaliser counts the unexpanded cells at their centres' values.
    assert!(offset.abs() < 0.01, "the normaliser is off by {offset}");
    assert!(covered > 0.95, "the fine cells hold {covered} of the full grid's mass");
    let mode = &sparse.top_modes(1, 0.5).unwrap()[0];
    assert_eq!(mode.index, full.argmax());
    // A normalised density: the masses add up to one, and the entropy is the full grid's.
    let total: f64 = sparse.cells().iter().map(|c| sparse.mass(c)).sum();
    assert!((total - 1.0).abs() < 1e-9, "{total}");
    assert!((sparse.entropy() - full.entropy()).abs() < 0.05, "{} vs {}", sparse.entropy(), full.entropy());
}

#[test]
fn coarse_to_fine_samples_follow_its_cell_masses() {
    // Bins: the level-2 cells of the hierarchy centred on the fine level (level 4 here), which
    // every coarse-to-fine cell nests in.
    let model = peaks();
    let fine = 4;
    let sparse =
        coarse_to_fine(&model, &(), &CoarseToFine { level: fine, keep: 128, ..CoarseToFine::default() }).unwrap();
    let coarse = HopfGrid::new(2).unwrap();
    let fine_step = 2.0 * std::f64::consts::PI / (6 << fine) as f64;
    let bin = |r: &Rotation3<f64>| {
        let (z, phi, t) = hopf_coordinates(r);
        let tilt = (((t + 0.5 * fine_step) / coarse.tilt_step()).floor() as usize) % coarse.num_tilts();
        tilt * coarse.num_pixels() + cdshealpix::ring::hash(4, phi, z.asin()) as usize
    };
    let n = 100_000;
    let mut expected = vec![0.0; coarse.len()];
    for c in sparse.cells() {
        // A cell's level-2 ancestor: its tilt and its NESTED pixel shifted down.
        let npix = 12usize << (2 * c.level);
        let (t, p) = (c.index / npix, c.index % npix);
        let nested = cdshealpix::nested::get(c.level as u8).from_ring(p as u64) >> (2 * (c.level - 2));
        let ancestor = (t >> (c.level - 2)) * coarse.num_pixels() + cdshealpix::nested::get(2).to_ring(nested) as usize;
        expected[ancestor] += sparse.mass(c) * n as f64;
    }
    let samples = sparse.sample(n, &mut ChaCha8Rng::seed_from_u64(3));
    let mut counts = vec![0.0; coarse.len()];
    for r in &samples {
        counts[bin(r)] += 1.0;
    }
    let stat = chi2(&counts, &expected);
    assert!(passes(stat), "χ² {stat:?}");
}

#[test]
fn coarse_to_fine_refuses_bad_options() {
    let model = peaks();
    for (opts, word) in [
        (CoarseToFine { start_level: 3, level: 2, ..CoarseToFine::default() }, "level"),
        (CoarseToFine { level: 8, ..CoarseToFine::default() }, "at most 7"),
        (CoarseToFine { keep: 0, ..CoarseToFine::default() }, "at least one"),
        (CoarseToFine { mass: 0.0, ..CoarseToFine::default() }, "fraction"),
    ] {
        let e = coarse_to_fine(&model, &(), &opts).unwrap_err().to_string();
        assert!(e.contains(word), "{opts:?}: {e}");
    }
}
