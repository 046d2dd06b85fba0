//! Adam's update of one element and of a slice of elements, the arithmetic that the optimiser
//! (`hyperpose_train::adam`) and the hyper-layer's deferred gradient (`deferred_grad`) both
//! run, so that the two paths move a weight to the same bits.

/// Adam's coefficients for one parameter and step: `p -= step·m / (√v / bc2_sqrt + eps)` with `step` = lr / (1 − β₁ᵗ).
#[derive(Debug, Clone, Copy)]
pub struct AdamCoeffs {
    /// β₁, the first moment's decay.
    pub beta1: f32,
    /// β₂, the second moment's decay.
    pub beta2: f32,
    /// ε, added to the second moment's root.
    pub eps: f32,
    /// The step size, lr / (1 − β₁ᵗ).
    pub step: f32,
    /// √(1 − β₂ᵗ), the second moment's bias correction.
    pub bc2_sqrt: f32,
    /// The gradient's scale (clipping).
    pub gscale: f32,
}

impl AdamCoeffs {
    /// One element's update with gradient `g`, each product and sum rounded on its own (Rust
    /// does not contract them into fused multiply-adds), so that the eight-lane build of
    /// [`AdamCoeffs::update_slice`] gives the same bits.
    #[inline(always)]
    pub fn update(&self, p: &mut f32, m: &mut f32, v: &mut f32, g: f32) {
        let gi = g * self.gscale;
        let mi = self.beta1 * *m + (1.0 - self.beta1) * gi;
        let vi = self.beta2 * *v + (1.0 - self.beta2) * gi * gi;
        *m = mi;
        *v = vi;
        *p -= self.step * mi / (vi.sqrt() / self.bc2_sqrt + self.eps);
    }

    crate::simd_versions! {
        /// [`AdamCoeffs::update`] on every element of `p`, `m`, `v` with gradients `g` (equal
        /// lengths), on eight lanes where the CPU has AVX2: the same roundings (each operation is
        /// IEEE-exact on either width), half the square roots and divisions of the baseline's four
        /// lanes, which bounded the update of the hyper-layer once its gradient no longer came
        /// from memory (`deferred_grad`).
        #[inline]
        pub fn update_slice(&self, p: &mut [f32], m: &mut [f32], v: &mut [f32], g: &[f32])
            = <AdamCoeffs>::update_slice_plain for ["avx2" if crate::simd::avx2]
    }

    #[inline(always)]
    fn update_slice_plain(&self, p: &mut [f32], m: &mut [f32], v: &mut [f32], g: &[f32]) {
        let n = p.len();
        let (m, v, g) = (&mut m[..n], &mut v[..n], &g[..n]);
        for i in 0..n {
            self.update(&mut p[i], &mut m[i], &mut v[i], g[i]);
        }
    }
}
