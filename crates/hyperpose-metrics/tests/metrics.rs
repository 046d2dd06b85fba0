//! Metrics against hand-computed cases and brute-force references.

use hyperpose_metrics::*;
use nalgebra::{Rotation3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use so3_grid::{
    geodesic_distance, min_geodesic_distance, uniform_rotation, uniform_rotations, HopfGrid, SymmetryGroup,
};
use std::f64::consts::PI;

const LN_UNIFORM: f64 = -2.289_459_771_698_800_4; // ln(1/π²)

fn f32_rounded(r: &Rotation3<f64>) -> Rotation3<f64> {
    Rotation3::from_matrix_unchecked(r.matrix().map(|v| v as f32 as f64))
}

fn assert_matches_brute(set: &AnnotationSet, queries: &[Rotation3<f64>]) {
    for q in queries {
        let fast = set.nearest(q);
        let brute = set.rotations().iter().map(|a| geodesic_distance(q, a)).fold(f64::INFINITY, f64::min);
        if fast.1 != brute {
            let bi = set.rotations().iter().position(|a| geodesic_distance(q, a) == brute).unwrap();
            panic!("fast {fast:?} vs brute {brute} (index {bi}) kind {:?} for {q:?}", set.index_kind());
        }
        assert_eq!(geodesic_distance(q, &set.rotations()[fast.0]), fast.1);
    }
}

#[test]
fn uniform_density_gives_log_uniform_in_both_modes() {
    let grid = HopfGrid::new(2).unwrap();
    let density = GridDensity::from_logits(vec![3.5; grid.len()]).unwrap();
    let ann = SymmetryGroup::Icosahedral.equivalents(&uniform_rotations(1, 1)[0]);
    let ll = log_likelihood_nearest(&grid, &density, &ann).unwrap();
    assert!((ll - LN_UNIFORM).abs() < 1e-12, "{ll}");
    assert!((ll - (-2.2894)).abs() < 1e-4);
    // Exact mode: any logit equal to the grid's constant logit.
    let exact = log_likelihood_exact(&density, &vec![3.5; ann.len()]).unwrap();
    assert!((exact - LN_UNIFORM).abs() < 1e-12);
    assert!((density.entropy() + LN_UNIFORM).abs() < 1e-9);
}

#[test]
fn mass_on_annotated_modes_reaches_the_grid_ceiling() {
    let grid = HopfGrid::new(3).unwrap();
    let r = uniform_rotations(5, 1)[0];
    for (group, modes) in
        [(SymmetryGroup::Tetrahedral, 12.0f64), (SymmetryGroup::Octahedral, 24.0), (SymmetryGroup::Icosahedral, 60.0)]
    {
        let ann = group.equivalents(&r);
        let mut logits = vec![-1e4f32; grid.len()];
        let mut cells: Vec<usize> = ann.iter().map(|a| grid.nearest(a).0).collect();
        for &c in &cells {
            logits[c] = 0.0;
        }
        cells.sort_unstable();
        cells.dedup();
        assert_eq!(cells.len(), ann.len(), "modes fall into distinct cells");
        let density = GridDensity::from_logits(logits).unwrap();
        let ll = log_likelihood_nearest(&grid, &density, &ann).unwrap();
        let ceiling = (grid.len() as f64 / (PI * PI)).ln() - modes.ln();
        assert!((ll - ceiling).abs() < 1e-9, "{ll} vs {ceiling}");
    }
}

#[test]
fn reference_ceilings_on_the_l5_grid() {
    // Reference §2: 9.90 tet, 9.21 cube, 8.29 icosahedron on 2 359 296 cells.
    let n = HopfGrid::size_of_level(5) as f64;
    for (m, want) in [(12.0f64, 9.90), (24.0, 9.21), (60.0, 8.29)] {
        let got = (n / (PI * PI)).ln() - m.ln();
        assert!((got - want).abs() < 0.005, "{got} vs {want}");
    }
}

#[test]
fn spread_of_a_point_mass_at_an_annotation_is_zero() {
    let grid = HopfGrid::new(2).unwrap();
    let i = 1234;
    let r = grid.rotation(i);
    let mut logits = vec![-1e4f32; grid.len()];
    logits[i] = 0.0;
    let density = GridDensity::from_logits(logits).unwrap();
    for group in [
        SymmetryGroup::Cone { steps: 360 },
        SymmetryGroup::Cylinder { steps: 360 },
        SymmetryGroup::Icosahedral,
        SymmetryGroup::Octahedral,
    ] {
        let set = AnnotationSet::new(group.equivalents(&r)).unwrap();
        let s = spread_deg(&grid, &density, &set).unwrap();
        assert!(s.abs() < 1e-6, "{group:?}: {s}");
    }
    // And a point mass 10° away from a single annotation has spread 10°.
    let off = r * Rotation3::from_axis_angle(&Vector3::x_axis(), 10f64.to_radians());
    let set = AnnotationSet::new(vec![off]).unwrap();
    let s = spread_deg(&grid, &density, &set).unwrap();
    assert!((s - 10.0).abs() < 1e-9, "{s}");
}

#[test]
fn spread_of_uniform_density_matches_brute_force_and_theory() {
    let grid = HopfGrid::new(3).unwrap();
    let density = GridDensity::from_logits(vec![0.0; grid.len()]).unwrap();
    let ann = vec![uniform_rotations(9, 1)[0]];
    let set = AnnotationSet::new(ann.clone()).unwrap();
    let s = spread(&grid, &density, &set).unwrap();
    // E[angle] of a uniform rotation = π/2 + 2/π.
    let theory = PI / 2.0 + 2.0 / PI;
    assert!((s - theory).abs() < 0.01, "{s} vs {theory}");
    let rots = grid.rotations();
    let brute: f64 = rots.iter().map(|r| geodesic_distance(r, &ann[0]) / grid.len() as f64).sum();
    assert!((s - brute).abs() < 1e-12);
}

#[test]
fn circle_index_is_exact_on_symsol_like_sets() {
    let mut rng = ChaCha8Rng::seed_from_u64(42);
    let queries: Vec<_> = (0..3000).map(|_| uniform_rotation(&mut rng)).collect();
    for trial in 0..4 {
        let r = uniform_rotation(&mut rng);
        for group in [SymmetryGroup::Cone { steps: 360 }, SymmetryGroup::Cylinder { steps: 360 }] {
            let mut ann = group.equivalents(&r);
            if trial % 2 == 1 {
                // Stored as float32, as in the TFDS records.
                ann = ann.iter().map(f32_rounded).collect();
            }
            let set = AnnotationSet::new(ann).unwrap();
            let want = match group {
                SymmetryGroup::Cone { .. } => IndexKind::Circles(1),
                _ => IndexKind::Circles(2),
            };
            assert_eq!(set.index_kind(), want);
            assert_matches_brute(&set, &queries);
            // Queries very close to annotations and halfway between steps.
            let near: Vec<_> = set
                .rotations()
                .iter()
                .step_by(7)
                .map(|a| a * Rotation3::from_axis_angle(&Vector3::z_axis(), 0.5f64.to_radians()))
                .chain(set.rotations().iter().step_by(11).copied())
                .collect();
            assert_matches_brute(&set, &near);
        }
    }
}

#[test]
fn circle_index_handles_irregular_and_incomplete_circles() {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let r = uniform_rotation(&mut rng);
    // Random angles (unsorted, with gaps), plus a few unrelated rotations.
    let mut ann: Vec<_> = (0..200)
        .map(|_| {
            let t = rng.random::<f64>() * 1.5 * PI;
            r * Rotation3::from_axis_angle(&Vector3::z_axis(), t)
        })
        .collect();
    ann.extend((0..5).map(|_| uniform_rotation(&mut rng)));
    let set = AnnotationSet::new(ann).unwrap();
    assert_eq!(set.index_kind(), IndexKind::Circles(1));
    let queries: Vec<_> = (0..3000).map(|_| uniform_rotation(&mut rng)).collect();
    assert_matches_brute(&set, &queries);
}

#[test]
fn ball_index_is_exact_on_generic_sets() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let queries: Vec<_> = (0..2000).map(|_| uniform_rotation(&mut rng)).collect();
    // Several icosahedral orbits (300 rotations), exact and stored as float32.
    let ico: Vec<_> =
        (0..5).flat_map(|_| SymmetryGroup::Icosahedral.equivalents(&uniform_rotation(&mut rng))).collect();
    let ico32: Vec<_> = ico.iter().map(f32_rounded).collect();
    let random = uniform_rotations(77, 500);
    // Tight clusters: worst case for pruning margins.
    let c = uniform_rotation(&mut rng);
    let clustered: Vec<_> = (0..300)
        .map(|_| {
            let axis = Vector3::new(rng.random::<f64>() - 0.5, rng.random(), rng.random());
            c * Rotation3::new(axis.normalize() * rng.random::<f64>() * 0.05)
        })
        .collect();
    for ann in [ico, ico32, random, clustered] {
        let set = AnnotationSet::new(ann).unwrap();
        assert!(matches!(set.index_kind(), IndexKind::Balls(_)));
        assert_matches_brute(&set, &queries);
        // Queries on and right next to annotations, where traces are ill-conditioned.
        let near: Vec<_> = set
            .rotations()
            .iter()
            .step_by(5)
            .flat_map(|a| [*a, a * Rotation3::from_axis_angle(&Vector3::y_axis(), 1e-4)])
            .collect();
        assert_matches_brute(&set, &near);
    }
}

#[test]
fn small_sets_use_brute_force_and_agree_with_so3_grid() {
    for group in [SymmetryGroup::Octahedral, SymmetryGroup::Icosahedral] {
        let ann = group.equivalents(&uniform_rotations(4, 1)[0]);
        let set = AnnotationSet::new(ann.clone()).unwrap();
        assert_eq!(set.index_kind(), IndexKind::BruteForce);
        for q in uniform_rotations(5, 200) {
            let (i, d) = set.nearest(&q);
            let (j, e) = min_geodesic_distance(&q, &ann).unwrap();
            assert_eq!(i, j);
            assert!((d - e).abs() < 1e-7);
        }
        let ann32: Vec<_> = ann.iter().map(f32_rounded).collect();
        let set32 = AnnotationSet::new(ann32).unwrap();
        let near: Vec<_> = ann.iter().map(|a| a * Rotation3::from_axis_angle(&Vector3::x_axis(), 1e-5)).collect();
        assert_matches_brute(&set32, &near);
        assert_matches_brute(&set32, &uniform_rotations(6, 500));
    }
}

#[test]
fn fast_spread_equals_brute_force_spread() {
    let grid = HopfGrid::new(2).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(99);
    let logits: Vec<f32> = (0..grid.len()).map(|_| rng.random::<f32>() * 8.0).collect();
    let density = GridDensity::from_logits(logits).unwrap();
    let r = uniform_rotation(&mut rng);
    for group in
        [SymmetryGroup::Cone { steps: 360 }, SymmetryGroup::Cylinder { steps: 360 }, SymmetryGroup::Icosahedral]
    {
        let ann: Vec<_> = group.equivalents(&r).iter().map(f32_rounded).collect();
        let fast = spread(&grid, &density, &AnnotationSet::new(ann.clone()).unwrap()).unwrap();
        let brute = spread(&grid, &density, &AnnotationSet::brute_force(ann).unwrap()).unwrap();
        assert_eq!(fast, brute, "{group:?}");
    }
}

#[test]
fn spread_rejects_a_density_of_the_wrong_size() {
    let grid = HopfGrid::new(1).unwrap();
    let density = GridDensity::from_logits(vec![0.0; 10]).unwrap();
    let set = AnnotationSet::new(vec![Rotation3::identity()]).unwrap();
    let err = spread(&grid, &density, &set).unwrap_err();
    assert!(matches!(err, MetricsError::LengthMismatch { expected: 576, got: 10, .. }));
    assert!(err.to_string().contains("576"));
}

#[test]
fn bad_inputs_are_errors() {
    assert!(matches!(GridDensity::from_logits(vec![]), Err(MetricsError::Empty { .. })));
    assert!(matches!(GridDensity::from_logits(vec![0.0, f32::NAN]), Err(MetricsError::NonFinite { index: 1, .. })));
    assert!(AnnotationSet::new(vec![]).is_err());
    let nan = Rotation3::from_matrix_unchecked(nalgebra::Matrix3::repeat(f64::NAN));
    assert!(AnnotationSet::new(vec![nan]).is_err());
    assert!(summarize_errors(&[]).is_err());
    assert!(summarize_errors(&[1.0, f64::INFINITY]).is_err());
    assert!("bogus".parse::<LikelihoodMode>().is_err());
    assert_eq!("nearest-grid".parse::<LikelihoodMode>().unwrap(), LikelihoodMode::NearestGrid);
}

#[test]
fn density_normalisation_and_argmax() {
    let logits = vec![0.0f32, 2.0, 2.0, -1.0];
    let d = GridDensity::from_logits(logits).unwrap();
    let p = d.probabilities();
    assert!((p.iter().sum::<f64>() - 1.0).abs() < 1e-12);
    let e2 = 2f64.exp();
    assert!((p[1] - e2 / (1.0 + 2.0 * e2 + (-1f64).exp())).abs() < 1e-12);
    assert_eq!(d.argmax(), 1, "first index on ties");
    // log p integrates to 1 over cells of volume π²/N.
    let total: f64 = (0..4).map(|i| d.log_density(i).exp() * PI * PI / 4.0).sum();
    assert!((total - 1.0).abs() < 1e-12);
    let f = d.log_densities_f32();
    assert!((f[3] as f64 - d.log_density(3)).abs() < 1e-5);
}

#[test]
fn accuracy_and_median_on_known_errors() {
    let s = summarize_errors(&[1.0, 15.0, 15.0001, 30.0, 45.0, 90.0]).unwrap();
    assert_eq!(s.count, 6);
    assert!((s.acc15 - 2.0 / 6.0).abs() < 1e-15, "≤ 15 counts 15 itself");
    assert!((s.acc30 - 4.0 / 6.0).abs() < 1e-15);
    assert!((s.median_deg - (15.0001 + 30.0) / 2.0).abs() < 1e-12);
    assert_eq!(median(&[3.0, 1.0, 2.0]).unwrap(), 2.0);
}

#[test]
fn symmetric_error_is_the_min_over_annotations() {
    let r = uniform_rotations(8, 1)[0];
    let set = AnnotationSet::new(SymmetryGroup::Octahedral.equivalents(&r)).unwrap();
    // 90° about z is a cube symmetry: error 0; then 20° further about x.
    let sym = r * Rotation3::from_axis_angle(&Vector3::z_axis(), PI / 2.0);
    assert!(error_deg(&sym, &set) < 1e-6);
    let off = sym * Rotation3::from_axis_angle(&Vector3::x_axis(), 20f64.to_radians());
    assert!((error_deg(&off, &set) - 20.0).abs() < 1e-9);
}

#[test]
fn refinement_climbs_to_the_peak() {
    let target = uniform_rotations(12, 1)[0];
    let start = target * Rotation3::from_axis_angle(&Vector3::y_axis(), 3f64.to_radians());
    // A logit-like objective: sharp peak at the target.
    let f = |r: &Rotation3<f64>| -50.0 * geodesic_distance(r, &target).powi(2);
    let opts = RefineOptions { steps: 200, step_size: 2e-3, ..RefineOptions::default() };
    let out = refine(&start, f, &opts).unwrap();
    let before = geodesic_distance(&start, &target).to_degrees();
    let after = geodesic_distance(&out.rotation, &target).to_degrees();
    assert!(after < 0.1 && after < before, "{before}° → {after}°");
    assert!(out.value >= f(&start));
    // Zero steps return the start.
    let none = refine(&start, f, &RefineOptions { steps: 0, ..opts }).unwrap();
    assert_eq!(none.rotation, start);
    assert!(refine(&start, f, &RefineOptions { step_size: -1.0, ..opts }).is_err());
    // The batched form gives the same path; a wrong-length batch is an error at the start.
    let batched = refine_batched(&start, |rs| rs.iter().map(f).collect(), &opts).unwrap();
    assert_eq!(batched, out);
    assert!(refine_batched(&start, |_| Vec::new(), &opts).is_err());
}

#[test]
fn refinement_with_supplied_gradient_matches_numerical() {
    // f(q) = (q · t)²: maximised at ±t.
    let t = nalgebra::UnitQuaternion::from_rotation_matrix(&uniform_rotations(13, 1)[0]);
    let start = t.to_rotation_matrix() * Rotation3::from_axis_angle(&Vector3::x_axis(), 0.1);
    let opts = RefineOptions { steps: 50, step_size: 0.05, ..RefineOptions::default() };
    let analytic = refine_with_gradient(
        &start,
        |q| {
            let d = q.coords.dot(&t.coords);
            (d * d, 2.0 * d * t.coords)
        },
        &opts,
    )
    .unwrap();
    let numeric = refine(
        &start,
        |r| {
            let q = nalgebra::UnitQuaternion::from_rotation_matrix(r);
            q.coords.dot(&t.coords).powi(2)
        },
        &opts,
    )
    .unwrap();
    let target = t.to_rotation_matrix();
    assert!(geodesic_distance(&analytic.rotation, &target) < 0.01);
    assert!(geodesic_distance(&numeric.rotation, &target) < 0.01);
}

#[test]
fn modes_of_a_cube_density_are_its_symmetries() {
    let grid = HopfGrid::new(3).unwrap();
    let r = uniform_rotations(21, 1)[0];
    let set = AnnotationSet::new(SymmetryGroup::Octahedral.equivalents(&r)).unwrap();
    let logits: Vec<f32> =
        (0..grid.len()).map(|i| -(set.min_distance(&grid.rotation(i)).powi(2) * 200.0) as f32).collect();
    let density = GridDensity::from_logits(logits).unwrap();
    let modes = top_modes(&grid, &density, 30, 30f64.to_radians(), f64::INFINITY).unwrap();
    assert_eq!(modes.len(), 30);
    for m in &modes[..24] {
        assert!(set.min_distance(&m.rotation).to_degrees() < 6.0);
    }
    for w in modes.windows(2) {
        assert!(w[0].log_density >= w[1].log_density);
    }
    let count = estimate_mode_count(&grid, &density, &ModeCountOptions::default()).unwrap();
    assert_eq!(count, 24);
    // A single sharp peak: one mode.
    let mut one = vec![-50f32; grid.len()];
    one[17] = 0.0;
    let d1 = GridDensity::from_logits(one).unwrap();
    assert_eq!(estimate_mode_count(&grid, &d1, &ModeCountOptions::default()).unwrap(), 1);
    assert!(d1.entropy() < density.entropy());
}

#[test]
fn report_aggregates_and_renders_the_paper_layout() {
    let mut b = ReportBuilder::new();
    let img = |ll, s, e| ImageMetrics { log_likelihood: ll, spread_deg: s, error_deg: e };
    b.add("cone", img(5.0, 1.0, 2.0));
    b.add("cone", img(7.0, 3.0, 40.0));
    b.add("cube", img(1.0, 10.0, 10.0));
    b.add("tetX", img(8.0, 0.5, 1.0));
    let r = b.finish().unwrap();
    let cone = r.per_class["cone"];
    assert_eq!(cone.count, 2);
    assert_eq!(cone.log_likelihood, 6.0);
    assert_eq!(cone.spread_deg, 2.0);
    assert_eq!(cone.acc15, 0.5);
    assert_eq!(cone.median_deg, 21.0);
    assert!((r.mean.log_likelihood - 5.0).abs() < 1e-12, "mean over classes");
    assert_eq!(r.mean.count, 4);
    assert!((r.overall.log_likelihood - 21.0 / 4.0).abs() < 1e-12, "pooled");
    let md = r.markdown();
    assert!(md.contains("| SYMSOL I | cone | cube | avg. |"), "{md}");
    assert!(md.contains("| SYMSOL II | tetX | avg. |"), "{md}");
    assert!(md.contains("| log likelihood ↑ | 6.00 | 1.00 | 3.50 |"), "{md}");
    let json = serde_json::to_value(&r).unwrap();
    assert_eq!(json["per_class"]["cube"]["count"], 1);
    assert!(json["mean"]["spread_deg"].is_number());
    let back: Report = serde_json::from_value(json).unwrap();
    assert_eq!(back, r);
    assert!(ReportBuilder::new().finish().is_err());
}

#[test]
fn markdown_orders_symsol_columns_like_the_paper() {
    let mut b = ReportBuilder::new();
    let m = ImageMetrics { log_likelihood: 1.0, spread_deg: 1.0, error_deg: 1.0 };
    for c in ["icosa", "tet", "cyl", "cube", "cone", "sphereX", "tetX", "cylO"] {
        b.add(c, m);
    }
    let md = b.finish().unwrap().markdown();
    assert!(md.contains("| SYMSOL I | cone | cyl. | tet. | cube | ico. | avg. |"));
    assert!(md.contains("| SYMSOL II | sphX | cylO | tetX | avg. |"));
}

/// A grid that counts how many rotations are asked of it.
struct Counting<'a>(&'a HopfGrid, std::sync::atomic::AtomicUsize);

impl RotationSource for Counting<'_> {
    fn count(&self) -> usize {
        self.0.len()
    }
    fn rotation_at(&self, i: usize) -> Rotation3<f64> {
        self.1.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        self.0.rotation(i)
    }
}

#[test]
fn pruned_spread_is_within_its_tolerance_of_the_brute_force_and_skips_cells() {
    let grid = HopfGrid::new(3).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let r = uniform_rotation(&mut rng);
    let ann = SymmetryGroup::Tetrahedral.equivalents(&r);
    let modes = AnnotationSet::new(ann.clone()).unwrap();
    let brute_set = AnnotationSet::brute_force(ann).unwrap();
    let rots = grid.rotations();
    for kappa in [30.0, 300.0, 3000.0] {
        // A density peaked on the modes: most cells carry negligible mass.
        let logits: Vec<f32> = rots.iter().map(|q| (-kappa * modes.min_distance(q).powi(2)) as f32).collect();
        let density = GridDensity::from_logits(logits).unwrap();
        let lse = density.log_sum_exp();
        let brute: f64 =
            rots.iter().zip(density.logits()).map(|(q, &l)| (l as f64 - lse).exp() * brute_set.min_distance(q)).sum();
        let exact = spread_with_tolerance(&grid, &density, &brute_set, 0.0).unwrap();
        assert!((exact - brute).abs() < 1e-12, "κ {kappa}: {exact} vs {brute}");
        for tol in [SPREAD_TOLERANCE, 1e-4, 1e-2] {
            let counting = Counting(&grid, Default::default());
            let pruned = spread_with_tolerance(&counting, &density, &modes, tol).unwrap();
            let visited = counting.1.into_inner();
            assert!(
                pruned <= brute + 1e-12 && pruned >= brute - tol - 1e-12,
                "κ {kappa}, tol {tol}: {pruned} vs {brute}"
            );
            if kappa >= 300.0 {
                assert!(visited < grid.len() / 2, "κ {kappa}, tol {tol}: visited {visited} of {}", grid.len());
            }
        }
        assert_eq!(
            spread(&grid, &density, &modes).unwrap(),
            spread_with_tolerance(&grid, &density, &modes, SPREAD_TOLERANCE).unwrap()
        );
    }
    // A flat density cannot be pruned: every cell is visited.
    let flat = GridDensity::from_logits(vec![0.0; grid.len()]).unwrap();
    let counting = Counting(&grid, Default::default());
    spread(&counting, &flat, &modes).unwrap();
    assert_eq!(counting.1.into_inner(), grid.len());
    assert!(spread_with_tolerance(&grid, &flat, &modes, -1.0).is_err());
    assert!(spread_with_tolerance(&grid, &flat, &modes, f64::NAN).is_err());
}
