//! [`RowNorm`], a running normalizer's statistics in the kernels' precision, applied row by
//! row with the derivative the backward passes need.
//!
//! The statistics themselves are owned and updated elsewhere ([`crate::normalizer`]); this is
//! only their frozen form inside a loss, kept out of the MLP code because it sits in front of
//! the networks, not inside them.

use super::float::Real;

/// A row normalizer's statistics in the working precision: `clip((x - mean) * inv_std)`,
/// computed as the candle path's `FrozenNorm` computes it.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RowNorm<T> {
    pub enabled: bool,
    pub clip: T,
    pub mean: Vec<T>,
    pub std: Vec<T>,
    pub inv_std: Vec<T>,
}

impl<T: Real> RowNorm<T> {
    /// Refreshes from running statistics, reusing the buffers.
    pub fn set(&mut self, n: &crate::normalizer::RunningNorm) {
        self.enabled = n.enabled;
        self.clip = T::from_f64(n.clip);
        let d = n.dim();
        self.mean.clear();
        self.std.clear();
        self.inv_std.clear();
        for i in 0..d {
            let s = (n.var()[i] + crate::normalizer::VAR_EPS).sqrt();
            self.mean.push(T::from_f64(n.mean()[i]));
            self.std.push(T::from_f64(s));
            self.inv_std.push(T::from_f64(1.0 / s));
        }
    }

    pub fn from_running(n: &crate::normalizer::RunningNorm) -> Self {
        let mut r = RowNorm {
            enabled: false,
            clip: T::ZERO,
            mean: Vec::new(),
            std: Vec::new(),
            inv_std: Vec::new(),
        };
        r.set(n);
        r
    }

    pub fn dim(&self) -> usize {
        self.mean.len()
    }

    /// `clip((x - mean) * inv_std)` of one row into `out` (the identity when disabled).
    #[inline]
    pub fn normalize_row(&self, x: &[T], out: &mut [T]) {
        if !self.enabled {
            out.copy_from_slice(x);
            return;
        }
        for (((o, &xi), &m), &s) in out.iter_mut().zip(x).zip(&self.mean).zip(&self.inv_std) {
            let z = (xi - m) * s;
            *o = if z < -self.clip {
                -self.clip
            } else if z > self.clip {
                self.clip
            } else {
                z
            };
        }
    }

    /// Normalizes `rows` rows of `x` (`dim` columns) into `out`.
    pub fn normalize_rows(&self, x: &[T], out: &mut [T]) {
        let d = self.dim();
        for (xr, or) in x.chunks_exact(d).zip(out.chunks_exact_mut(d)) {
            self.normalize_row(xr, or);
        }
    }

    /// The derivative of [`RowNorm::normalize_row`] at its output `z`, times `g`, in place:
    /// `inv_std` where the clip is inactive, 0 where it clipped.
    #[inline]
    pub fn backward_row(&self, z: &[T], g: &mut [T]) {
        if !self.enabled {
            return;
        }
        for ((g, &z), &s) in g.iter_mut().zip(z).zip(&self.inv_std) {
            // |z| < clip exactly where the clamp was inactive
            *g = if z < self.clip && z > -self.clip {
                *g * s
            } else {
                T::ZERO
            };
        }
    }
}
