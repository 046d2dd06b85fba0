//! Exact nearest-annotation queries without an N × M brute force.
//!
//! Spread and symmetric errors need, for every grid rotation Q, the geodesic distance to
//! the closest of M annotated equivalent rotations. SYMSOL's cone and cylinder carry
//! 360–720 annotations (1° steps of Rz(θ)), so a brute force over the 2.36 M-point grid
//! would cost 1.7 G distance evaluations per image. [`AnnotationSet`] instead picks, once
//! per image, a query structure from the annotations themselves:
//!
//! * **Circles** — annotations of the form `C·Rz(θ_k)` (cone; cylinder = two such circles,
//!   `C` and `C·Rx(π)`). For one circle, `tr((C·Rz(θ))ᵀ Q) = M₂₂ + A·cos(θ − φ)` with
//!   `M = Cᵀ Q`, `A = hypot(M₀₀+M₁₁, M₁₀−M₀₁)`, `φ = atan2(M₁₀−M₀₁, M₀₀+M₁₁)`. The trace
//!   falls monotonically as |θ − φ| grows, so the discrete optimum is next to φ in the
//!   sorted angle list: the query walks outwards from φ on both sides and stops as soon
//!   as no further angle can win. The angles need not be evenly spaced or complete.
//! * **Balls** — any other large set: annotations are grouped around √M centres; the
//!   triangle inequality `d(Q, a) ≥ d(Q, c) − r` prunes whole groups.
//! * **Brute force** for small sets (M ≤ 128: tetrahedron 12, cube 24, icosahedron 60),
//!   where 9 multiply-adds per annotation beat any pruning.
//!
//! All three are **exact**. Candidates are compared by the trace `tr(Qᵀ A_k)` (9
//! multiply-adds), and [`so3_grid::geodesic_distance`] is evaluated only for those whose
//! trace is within a tolerance τ of the best; pruning only drops annotations that provably
//! cannot be the minimum. τ and the pruning margins absorb the deviation of stored (often
//! float32, hence not exactly orthogonal) annotations and queries from exact rotations, and
//! floating-point rounding. The result therefore equals the brute-force minimum
//! `min_k geodesic_distance(Q, A_k)` bit for bit (the tests check this on random sets).
//!
//! Why a trace tolerance suffices: for exact rotations the angle is a decreasing function
//! of the trace. If Q and A deviate from exact rotations Q̄, Ā by at most `e` (Frobenius),
//! the trace moves by at most `τ₀ = √3·(e_Q(√3+e_A) + √3·e_A)` and the angle by at most η
//! (see `PERTURBATION_GAIN`); the annotation of smallest angle then has a trace within
//! `4η + 2τ₀` of the largest trace.

use crate::error::{check_finite, MetricsError};
use nalgebra::{Matrix3, Rotation3, Vector3};
use so3_grid::{geodesic_distance, project_to_so3};
use std::f64::consts::{PI, TAU};

const SQRT_3: f64 = 1.732_050_807_568_877_2;

/// Sets up to this size are searched exhaustively.
const BRUTE_FORCE_MAX: usize = 128;
/// A circle needs at least this many members to be worth its own index.
const CIRCLE_MIN_MEMBERS: usize = 8;
/// At most this many circles are tried before the set is treated as generic.
const MAX_CIRCLES: usize = 8;
/// Annotations left over after circle detection that are still searched exhaustively.
const MAX_LEFTOVER: usize = 16;
/// Largest Frobenius deviation ‖A − C·Rz(θ)‖ accepted as "on the circle". Float32
/// annotations deviate by ~2e-7; the bound enters the pruning margin, so exactness does not
/// depend on it — only speed does.
const CIRCLE_TOLERANCE: f64 = 1e-5;
/// Bound on how far the geodesic distance to a stored matrix A can move away from the
/// distance to its nearest exact rotation Ā, per unit of `‖A − Ā‖_F · ‖Q‖_F`.
/// `geodesic_distance` is the angle of the 2-vector (tr − 1, ‖skew‖), which moves by at most
/// √5·e for a perturbation e of QᵀA and has length 2 for a rotation: the angle moves by at
/// most ≈ 1.2·e; 4 leaves room.
const PERTURBATION_GAIN: f64 = 4.0;
/// Margin on angles for rounding in `geodesic_distance` (atan2-based, ~1e-15 rad).
const ANGLE_SLACK: f64 = 1e-9;
/// Margin on traces for rounding (traces are sums of 9 products of size ≤ 1).
const TRACE_SLACK: f64 = 1e-12;
/// Candidates kept inline before spilling to the heap (near-ties are rare).
const INLINE_CANDIDATES: usize = 4;

/// A set of annotated equivalent rotations prepared for exact nearest-annotation queries.
///
/// Build it once per image; queries are `Sync` and meant to be run in parallel over a grid.
#[derive(Debug, Clone)]
pub struct AnnotationSet {
    rotations: Vec<Rotation3<f64>>,
    /// max_k ‖A_k − proj_SO(3)(A_k)‖_F.
    max_deviation: f64,
    index: Index,
}

/// The query structure chosen for a set.
#[derive(Debug, Clone)]
enum Index {
    Brute,
    Circles { circles: Vec<Circle>, leftover: Vec<usize> },
    Balls(Vec<Ball>),
}

/// Annotations `A_k ≈ base·Rz(angle_k)`, sorted by angle in `[0, 2π)`.
#[derive(Debug, Clone)]
struct Circle {
    base: Matrix3<f64>,
    angles: Vec<f64>,
    members: Vec<usize>,
    /// `(cos, sin)` of each angle.
    cos_sin: Vec<(f64, f64)>,
    /// `buckets[j]` = number of angles below `j·2π/B` (`B = buckets.len() − 1`): a rank
    /// query starts there and scans the few angles of one bucket, instead of a binary search
    /// (whose dependent loads dominated the circle query).
    buckets: Vec<u32>,
    /// max_k ‖A_k − base·Rz(angle_k)‖_F (`base` is an exact rotation).
    max_deviation: f64,
}

/// Annotations within `radius` (radians, by `geodesic_distance`) of annotation `centre`.
#[derive(Debug, Clone)]
struct Ball {
    centre: usize,
    radius: f64,
    members: Vec<usize>,
}

/// Which strategy an [`AnnotationSet`] uses (for reports and tests).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum IndexKind {
    /// Exhaustive search.
    BruteForce,
    /// Rz(θ) circles (the number of circles is given).
    Circles(usize),
    /// Triangle-inequality pruning over this many balls.
    Balls(usize),
}

impl AnnotationSet {
    /// Prepares `rotations` for queries.
    ///
    /// Errors if the set is empty or a rotation holds non-finite entries.
    pub fn new(rotations: Vec<Rotation3<f64>>) -> Result<AnnotationSet, MetricsError> {
        if rotations.is_empty() {
            return Err(MetricsError::Empty { what: "annotation set" });
        }
        for (i, r) in rotations.iter().enumerate() {
            if let Some(v) = r.matrix().iter().find(|v| !v.is_finite()) {
                return Err(MetricsError::NonFinite { what: "annotation rotation", index: i, value: *v });
            }
        }
        let max_deviation =
            rotations.iter().map(|r| (r.matrix() - project_to_so3(r.matrix()).matrix()).norm()).fold(0.0, f64::max);
        let index = if rotations.len() <= BRUTE_FORCE_MAX {
            Index::Brute
        } else if let Some((circles, leftover)) = detect_circles(&rotations) {
            Index::Circles { circles, leftover }
        } else {
            Index::Balls(build_balls(&rotations))
        };
        Ok(AnnotationSet { rotations, max_deviation, index })
    }

    /// Like [`AnnotationSet::new`], always searching exhaustively (the reference for tests
    /// and benchmarks).
    pub fn brute_force(rotations: Vec<Rotation3<f64>>) -> Result<AnnotationSet, MetricsError> {
        let mut set = AnnotationSet::new(rotations)?;
        set.index = Index::Brute;
        Ok(set)
    }

    /// The annotations, in the order given.
    pub fn rotations(&self) -> &[Rotation3<f64>] {
        &self.rotations
    }

    /// Number of annotations (never 0).
    pub fn len(&self) -> usize {
        self.rotations.len()
    }

    /// Always `false`: an empty set is rejected by the constructor.
    pub fn is_empty(&self) -> bool {
        self.rotations.is_empty()
    }

    /// The strategy chosen for this set.
    pub fn index_kind(&self) -> IndexKind {
        match &self.index {
            Index::Brute => IndexKind::BruteForce,
            Index::Circles { circles, .. } => IndexKind::Circles(circles.len()),
            Index::Balls(balls) => IndexKind::Balls(balls.len()),
        }
    }

    /// Geodesic distance (radians) from `q` to the closest annotation.
    pub fn min_distance(&self, q: &Rotation3<f64>) -> f64 {
        self.nearest(q).1
    }

    /// Index and geodesic distance (radians) of the annotation closest to `q`; equal to the
    /// brute-force `min_k geodesic_distance(q, A_k)` (on ties, the lowest such index).
    pub fn nearest(&self, q: &Rotation3<f64>) -> (usize, f64) {
        let eq = ExactQuery::new(q);
        let tol = Tolerances::new(eq.deviation, self.max_deviation);
        let mut cands = Candidates::new(tol.select);
        let qm = q.matrix();
        match &self.index {
            Index::Brute => {
                for (k, a) in self.rotations.iter().enumerate() {
                    cands.push(k, a.matrix().dot(qm));
                }
            }
            Index::Circles { circles, leftover } => {
                for &k in leftover {
                    cands.push(k, self.rotations[k].matrix().dot(qm));
                }
                for c in circles {
                    self.query_circle(c, qm, &eq, &tol, &mut cands);
                }
            }
            Index::Balls(balls) => self.query_balls(balls, q, &tol, &mut cands),
        }
        cands.finish(q, &self.rotations)
    }

    /// Walks outwards from the continuous optimum φ; see the module documentation.
    fn query_circle(&self, c: &Circle, qm: &Matrix3<f64>, eq: &ExactQuery, tol: &Tolerances, cands: &mut Candidates) {
        let m = c.base.transpose() * eq.rotation;
        let a = m[(0, 0)] + m[(1, 1)];
        let b = m[(1, 0)] - m[(0, 1)];
        let phi = b.atan2(a).rem_euclid(TAU);
        // tr(Q̄ᵀ·base·Rz(θ_k)) = M₂₂ + a·cos θ_k + b·sin θ_k, the trace between two exact
        // rotations: it falls as |θ_k − φ| grows.
        let model = |pos: usize| {
            let (cos, sin) = c.cos_sin[pos];
            m[(2, 2)] + a * cos + b * sin
        };
        // |tr(QᵀA_k) − model| ≤ this; an annotation whose model trace is below
        // best − margin has a real trace below best − select and cannot win.
        let margin = tol.select + tol.trace_shift(c.max_deviation) + TRACE_SLACK;
        let n = c.angles.len();
        let start = c.rank(phi);
        // Forward half: offsets θ − φ in [0, π); the other n − forward lie in [−π, 0).
        let anti = phi + PI;
        let forward = if anti < TAU { c.rank(anti) - start } else { n - start + c.rank(anti - TAU) };
        let visit = |pos: usize, cands: &mut Candidates| -> bool {
            if model(pos) < cands.best_trace - margin {
                return false;
            }
            let k = c.members[pos];
            cands.push(k, self.rotations[k].matrix().dot(qm));
            true
        };
        // Each half in order of increasing |θ − φ|, until the model says nothing can win.
        for step in 0..forward {
            if !visit((start + step) % n, cands) {
                break;
            }
        }
        for step in 1..=n - forward {
            if !visit((start + n - step) % n, cands) {
                break;
            }
        }
    }

    fn query_balls(&self, balls: &[Ball], q: &Rotation3<f64>, tol: &Tolerances, cands: &mut Candidates) {
        // (lower bound on the angle to any member, ball), cheapest first; √M of them.
        let mut order: Vec<(f64, usize)> = balls
            .iter()
            .enumerate()
            .map(|(i, b)| (geodesic_distance(q, &self.rotations[b.centre]) - b.radius, i))
            .collect();
        order.sort_by(|x, y| x.0.total_cmp(&y.0));
        let qm = q.matrix();
        let mut best_angle = f64::INFINITY;
        let mut best_at = usize::MAX;
        for (lower, i) in order {
            if best_at != cands.best_index {
                best_at = cands.best_index;
                best_angle = geodesic_distance(q, &self.rotations[best_at]);
            }
            // The best-trace annotation is within 2η of the minimum angle, so a ball whose
            // members are all farther than best_angle + margin holds no minimum.
            if lower - tol.ball_angle > best_angle {
                break;
            }
            for &k in &balls[i].members {
                cands.push(k, self.rotations[k].matrix().dot(qm));
            }
        }
    }
}

/// A query as an exact rotation plus how far the given matrix is from it: queries built
/// from float32 data are not exactly orthogonal, and the pruning models assume rotations.
struct ExactQuery {
    rotation: Matrix3<f64>,
    /// Bound on ‖Q − rotation‖_F.
    deviation: f64,
}

impl ExactQuery {
    fn new(q: &Rotation3<f64>) -> ExactQuery {
        let m = q.matrix();
        let orth = (m.transpose() * m - Matrix3::identity()).norm();
        if orth <= 1e-12 {
            // Q = Q̄(I + S) with ‖QᵀQ − I‖ ≈ 2‖S‖: Q itself serves, within `orth`.
            ExactQuery { rotation: *m, deviation: orth }
        } else {
            let p = *project_to_so3(m).matrix();
            ExactQuery { rotation: p, deviation: (m - p).norm() }
        }
    }
}

/// Tolerances of one query, from the deviations of query and annotations from SO(3).
struct Tolerances {
    query_deviation: f64,
    /// Candidates with a trace within this of the best are compared by angle.
    select: f64,
    /// Angle margin for ball pruning.
    ball_angle: f64,
}

impl Tolerances {
    fn new(query_deviation: f64, set_deviation: f64) -> Tolerances {
        let eta = PERTURBATION_GAIN * (set_deviation * SQRT_3 + query_deviation * (SQRT_3 + set_deviation));
        let shift = SQRT_3 * (query_deviation * (SQRT_3 + set_deviation) + SQRT_3 * set_deviation);
        Tolerances {
            query_deviation,
            select: 4.0 * eta + 2.0 * shift + TRACE_SLACK,
            // Triangle inequality among three perturbed matrices (query, centre, member),
            // plus the 2η by which the best-trace candidate may exceed the minimum angle.
            ball_angle: 3.0 * PERTURBATION_GAIN * (set_deviation + query_deviation) * (2.0 * SQRT_3 + 1.0)
                + 2.0 * eta
                + 3.0 * ANGLE_SLACK,
        }
    }

    /// Bound on |tr(QᵀA) − tr(Q̄ᵀP)| when ‖A − P‖_F ≤ `deviation` and P is a rotation.
    fn trace_shift(&self, deviation: f64) -> f64 {
        SQRT_3 * (self.query_deviation * (SQRT_3 + deviation) + SQRT_3 * deviation)
    }
}

/// Annotations whose trace may still be the best, and the best trace so far.
struct Candidates {
    select: f64,
    best_trace: f64,
    best_index: usize,
    inline: [(usize, f64); INLINE_CANDIDATES],
    len: usize,
    spill: Vec<(usize, f64)>,
}

impl Candidates {
    fn new(select: f64) -> Candidates {
        Candidates {
            select,
            best_trace: f64::NEG_INFINITY,
            best_index: 0,
            inline: [(0, 0.0); INLINE_CANDIDATES],
            len: 0,
            spill: Vec::new(),
        }
    }

    #[inline]
    fn push(&mut self, k: usize, trace: f64) {
        if trace > self.best_trace {
            self.best_trace = trace;
            self.best_index = k;
        } else if trace < self.best_trace - self.select {
            return;
        }
        if self.len < INLINE_CANDIDATES {
            self.inline[self.len] = (k, trace);
            self.len += 1;
        } else {
            self.spill.push((k, trace));
        }
    }

    /// The minimum angle among candidates still within `select` of the best trace.
    fn finish(&self, q: &Rotation3<f64>, rotations: &[Rotation3<f64>]) -> (usize, f64) {
        let floor = self.best_trace - self.select;
        let mut best = (usize::MAX, f64::INFINITY);
        for &(k, t) in self.inline[..self.len].iter().chain(&self.spill) {
            if t >= floor {
                let d = geodesic_distance(q, &rotations[k]);
                if d < best.1 || (d == best.1 && k < best.0) {
                    best = (k, d);
                }
            }
        }
        best
    }
}

impl Circle {
    /// Number of angles `< x` (`angles.partition_point(|&t| t < x)`), through the buckets.
    #[inline]
    fn rank(&self, x: f64) -> usize {
        let b = self.buckets.len() - 1;
        let j = ((x / TAU * b as f64).max(0.0) as usize).min(b);
        // Bucket j's lower edge is ≤ x up to rounding: step back while the count overshoots.
        let mut i = self.buckets[j] as usize;
        while i > 0 && self.angles[i - 1] >= x {
            i -= 1;
        }
        while i < self.angles.len() && self.angles[i] < x {
            i += 1;
        }
        i
    }
}

/// Rank buckets of sorted angles in `[0, 2π)`, about two per angle.
fn rank_buckets(angles: &[f64]) -> Vec<u32> {
    let b = (2 * angles.len()).max(1);
    (0..=b).map(|j| angles.partition_point(|&t| t < j as f64 * TAU / b as f64) as u32).collect()
}

fn rz(theta: f64) -> Matrix3<f64> {
    *Rotation3::from_axis_angle(&Vector3::z_axis(), theta).matrix()
}

/// Greedy split of the set into Rz(θ) circles; `None` when the set does not look like a
/// few large circles (plus a handful of extra rotations).
fn detect_circles(rotations: &[Rotation3<f64>]) -> Option<(Vec<Circle>, Vec<usize>)> {
    let mut circles: Vec<Circle> = Vec::new();
    let mut leftover = Vec::new();
    for (k, r) in rotations.iter().enumerate() {
        let a = r.matrix();
        let mut placed = false;
        for c in circles.iter_mut() {
            let b = c.base.transpose() * a;
            // Best-fitting angle of the in-plane block; exact when b is an Rz.
            let theta = (b[(1, 0)] - b[(0, 1)]).atan2(b[(0, 0)] + b[(1, 1)]).rem_euclid(TAU);
            let deviation = (a - c.base * rz(theta)).norm();
            if deviation <= CIRCLE_TOLERANCE {
                c.angles.push(theta);
                c.members.push(k);
                c.max_deviation = c.max_deviation.max(deviation);
                placed = true;
                break;
            }
        }
        if !placed {
            if circles.len() < MAX_CIRCLES {
                // An exact rotation as base, so that model traces are between rotations.
                let base = *project_to_so3(a).matrix();
                circles.push(Circle {
                    base,
                    angles: vec![0.0],
                    cos_sin: Vec::new(),
                    buckets: Vec::new(),
                    members: vec![k],
                    max_deviation: (a - base).norm(),
                });
            } else {
                leftover.push(k);
            }
        }
    }
    // Small "circles" are just extra points.
    let (big, small): (Vec<Circle>, Vec<Circle>) =
        circles.into_iter().partition(|c| c.members.len() >= CIRCLE_MIN_MEMBERS);
    leftover.extend(small.into_iter().flat_map(|c| c.members));
    if big.is_empty() || leftover.len() > MAX_LEFTOVER {
        return None;
    }
    let big = big
        .into_iter()
        .map(|c| {
            let mut pairs: Vec<(f64, usize)> = c.angles.into_iter().zip(c.members).collect();
            pairs.sort_by(|x, y| x.0.total_cmp(&y.0));
            let angles: Vec<f64> = pairs.iter().map(|p| p.0).collect();
            Circle {
                base: c.base,
                buckets: rank_buckets(&angles),
                angles,
                cos_sin: pairs.iter().map(|p| (p.0.cos(), p.0.sin())).collect(),
                members: pairs.iter().map(|p| p.1).collect(),
                max_deviation: c.max_deviation,
            }
        })
        .collect();
    leftover.sort_unstable();
    Some((big, leftover))
}

/// Farthest-point centres (deterministic, starting at annotation 0), every annotation in
/// the ball of its nearest centre.
fn build_balls(rotations: &[Rotation3<f64>]) -> Vec<Ball> {
    let m = rotations.len();
    let k = (m as f64).sqrt().ceil() as usize;
    let mut centres = vec![0usize];
    let mut dist_to_centre: Vec<f64> = rotations.iter().map(|r| geodesic_distance(r, &rotations[0])).collect();
    let mut owner = vec![0usize; m];
    while centres.len() < k {
        let (far, &d) = dist_to_centre.iter().enumerate().max_by(|x, y| x.1.total_cmp(y.1)).expect("non-empty set");
        if d == 0.0 {
            break;
        }
        let ci = centres.len();
        centres.push(far);
        for (j, r) in rotations.iter().enumerate() {
            let dj = geodesic_distance(r, &rotations[far]);
            if dj < dist_to_centre[j] {
                dist_to_centre[j] = dj;
                owner[j] = ci;
            }
        }
    }
    let mut balls: Vec<Ball> = centres.iter().map(|&c| Ball { centre: c, radius: 0.0, members: Vec::new() }).collect();
    for j in 0..m {
        let b = &mut balls[owner[j]];
        b.members.push(j);
        b.radius = b.radius.max(dist_to_centre[j]);
    }
    balls
}

/// Geodesic distance in degrees from `estimate` to the closest annotation: the error of a
/// single estimate for a symmetric object.
pub fn error_deg(estimate: &Rotation3<f64>, annotations: &AnnotationSet) -> f64 {
    annotations.min_distance(estimate).to_degrees()
}

/// Checks a list of row-major matrices for finiteness and wraps them as rotations without
/// re-orthonormalising (stored annotations are used as they are, as in the literature).
pub fn rotations_from_row_major(rows: &[[f64; 9]]) -> Result<Vec<Rotation3<f64>>, MetricsError> {
    let flat: Vec<f64> = rows.iter().flatten().copied().collect();
    check_finite("row-major rotations", &flat)?;
    Ok(rows.iter().map(|m| Rotation3::from_matrix_unchecked(so3_grid::from_row_major(m))).collect())
}

#[cfg(test)]
mod rank_tests {
    use super::*;

    #[test]
    fn bucketed_rank_equals_binary_search() {
        let mut state = 12345u64;
        let mut next = || {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        for n in [1usize, 2, 7, 360] {
            let mut angles: Vec<f64> = (0..n).map(|_| next() * TAU).collect();
            // Duplicates and both ends of the range.
            angles.extend([0.0, angles[0], TAU - 1e-15]);
            angles.sort_by(f64::total_cmp);
            let c = Circle {
                base: Matrix3::identity(),
                buckets: rank_buckets(&angles),
                cos_sin: Vec::new(),
                members: Vec::new(),
                max_deviation: 0.0,
                angles: angles.clone(),
            };
            let mut xs: Vec<f64> = (0..2000).map(|_| next() * TAU).collect();
            xs.extend(angles.iter().copied());
            xs.extend([0.0, TAU, TAU - 1e-15, 1e-300]);
            for x in xs {
                assert_eq!(c.rank(x), angles.partition_point(|&t| t < x), "n {n}, x {x}");
            }
        }
    }
}
