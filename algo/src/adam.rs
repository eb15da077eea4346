//! Adam (Kingma & Ba) over one flat parameter vector, with its state on the host in f64 so
//! that it can be checkpointed exactly and a non-finite gradient can be refused before
//! anything is written.
//!
//! The state is kept per tensor of the networks it trains (`segments`: W_0, b_0, W_1, ... in
//! the order of the flat vector), which is how checkpoints store it.

use crate::config::AdamConfig;
use crate::error::{AlgoError, Result};

/// The constants of one step.
struct Coefficients {
    clip: f64,
    b1: f64,
    b2: f64,
    eps: f64,
    lr_t: f64,
}

#[inline(always)]
fn update_scalar(c: &Coefficients, p: &mut [f32], g: &[f32], m: &mut [f64], v: &mut [f64]) {
    for (((p, &g), m), v) in p.iter_mut().zip(g).zip(m).zip(v) {
        let g = g as f64 * c.clip;
        *m = c.b1 * *m + (1.0 - c.b1) * g;
        *v = c.b2 * *v + (1.0 - c.b2) * g * g;
        *p = (*p as f64 - c.lr_t * *m / (v.sqrt() + c.eps)) as f32;
    }
}

/// The update over one slice, as wide as the CPU allows: the crate targets the x86-64
/// baseline, where this f64 loop with a square root and a division per parameter took 6 % of
/// a model step. Every lane computes exactly what the scalar loop does.
fn update(c: &Coefficients, p: &mut [f32], g: &[f32], m: &mut [f64], v: &mut [f64]) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU supports the feature the function is compiled for
            return unsafe { update_avx512(c, p, g, m, v) };
        }
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: as above
            return unsafe { update_avx2(c, p, g, m, v) };
        }
    }
    update_scalar(c, p, g, m, v)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn update_avx512(c: &Coefficients, p: &mut [f32], g: &[f32], m: &mut [f64], v: &mut [f64]) {
    update_scalar(c, p, g, m, v)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn update_avx2(c: &Coefficients, p: &mut [f32], g: &[f32], m: &mut [f64], v: &mut [f64]) {
    update_scalar(c, p, g, m, v)
}

#[derive(Debug, Clone, PartialEq)]
pub struct Adam {
    pub cfg: AdamConfig,
    /// Steps taken so far (for the bias correction).
    pub step: u64,
    /// First and second moment estimates over the whole flat parameter vector.
    pub m: Vec<f64>,
    pub v: Vec<f64>,
    /// Length of each tensor, in order: the moments' split in checkpoints.
    segments: Vec<usize>,
}

impl Adam {
    /// Fresh state for parameters made of tensors of these lengths.
    pub fn new(cfg: &AdamConfig, segments: impl IntoIterator<Item = usize>) -> Self {
        let segments: Vec<usize> = segments.into_iter().collect();
        let len = segments.iter().sum();
        Adam {
            cfg: cfg.clone(),
            step: 0,
            m: vec![0.0; len],
            v: vec![0.0; len],
            segments,
        }
    }

    pub fn len(&self) -> usize {
        self.m.len()
    }

    pub fn is_empty(&self) -> bool {
        self.m.is_empty()
    }

    pub fn segments(&self) -> &[usize] {
        &self.segments
    }

    /// One step on `grads` (same length as `params`). Returns the gradient's global norm
    /// (before clipping). A non-finite gradient is refused and nothing changes.
    pub fn step(&mut self, params: &mut [f32], grads: &[f32]) -> Result<f64> {
        self.step_parts(&mut [(params, grads)])
    }

    /// One step over parameters held in several slices (e.g. two networks), in the order of
    /// this optimizer's state; the norm and its clipping are global over all of them.
    pub fn step_parts(&mut self, parts: &mut [(&mut [f32], &[f32])]) -> Result<f64> {
        let len: usize = parts.iter().map(|(p, _)| p.len()).sum();
        if len != self.m.len() || parts.iter().any(|(p, g)| p.len() != g.len()) {
            return Err(AlgoError::BadShape {
                what: "adam parameters",
                got: len,
                expected: self.m.len(),
            });
        }
        let norm = parts
            .iter()
            .flat_map(|(_, g)| g.iter())
            .map(|&x| (x as f64) * (x as f64))
            .sum::<f64>()
            .sqrt();
        if !norm.is_finite() {
            return Err(AlgoError::NonFinite { what: "gradient" });
        }
        let clip = match self.cfg.max_grad_norm {
            Some(max) if norm > max => max / norm,
            _ => 1.0,
        };
        let (b1, b2, eps) = (self.cfg.beta1, self.cfg.beta2, self.cfg.eps);
        let t = (self.step + 1) as i32;
        let lr_t = self.cfg.lr * (1.0 - b2.powi(t)).sqrt() / (1.0 - b1.powi(t));
        let c = Coefficients {
            clip,
            b1,
            b2,
            eps,
            lr_t,
        };
        let mut off = 0;
        for (params, grads) in parts.iter_mut() {
            let n = params.len();
            update(
                &c,
                params,
                grads,
                &mut self.m[off..off + n],
                &mut self.v[off..off + n],
            );
            off += n;
        }
        self.step += 1;
        Ok(norm)
    }

    /// The moments split per tensor, as checkpoints store them.
    pub(crate) fn split(&self) -> Vec<(Vec<f64>, Vec<f64>)> {
        let mut out = Vec::with_capacity(self.segments.len());
        let mut off = 0;
        for &len in &self.segments {
            out.push((
                self.m[off..off + len].to_vec(),
                self.v[off..off + len].to_vec(),
            ));
            off += len;
        }
        out
    }

    /// Copies tensor `i`'s moments in from a checkpoint (lengths checked by the caller).
    pub(crate) fn set_segment(&mut self, i: usize, m: &[f64], v: &[f64]) {
        let off: usize = self.segments[..i].iter().sum();
        let len = self.segments[i];
        self.m[off..off + len].copy_from_slice(m);
        self.v[off..off + len].copy_from_slice(v);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn adam_minimizes_a_quadratic_and_refuses_nan() {
        let mut x = vec![3.0f32, -2.0];
        let cfg = AdamConfig {
            lr: 0.1,
            ..AdamConfig::default()
        };
        let mut opt = Adam::new(&cfg, [1, 1]);
        for _ in 0..300 {
            let g: Vec<f32> = x.iter().map(|v| 2.0 * v).collect();
            opt.step(&mut x, &g).unwrap();
        }
        assert!(x.iter().all(|a| a.abs() < 1e-2), "{x:?}");
        let (before, xb) = (opt.clone(), x.clone());
        let err = opt.step(&mut x, &[f32::NAN, 1.0]);
        assert!(matches!(err, Err(AlgoError::NonFinite { .. })));
        assert_eq!(opt, before);
        assert_eq!(x, xb);
    }

    #[test]
    fn gradients_are_clipped_to_the_global_norm() {
        let cfg = AdamConfig {
            lr: 0.1,
            max_grad_norm: Some(1.0),
            ..AdamConfig::default()
        };
        let (mut a, mut b) = (Adam::new(&cfg, [2]), Adam::new(&cfg, [2]));
        let (mut pa, mut pb) = (vec![0.0f32; 2], vec![0.0f32; 2]);
        assert_eq!(a.step(&mut pa, &[30.0, 40.0]).unwrap(), 50.0);
        b.step(&mut pb, &[0.6, 0.8]).unwrap();
        for (x, y) in a.m.iter().zip(&b.m) {
            assert!((x - y).abs() < 1e-8, "{x} vs {y}");
        }
        for (x, y) in pa.iter().zip(&pb) {
            assert!((x - y).abs() < 1e-6, "{x} vs {y}");
        }
    }
}
