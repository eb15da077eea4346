//! Running observation normalization (ALGORITHM.md, "obs normalizer").
//!
//! `norm(s) = clip((s - mean) / sqrt(var + 1e-8), -clip, clip)` with the mean and variance of
//! every observation folded in so far (Chan et al.'s parallel update, in f64). Stats start at
//! mean 0, variance 1 with a pseudo-count of 1e-4 (as gym's `RunningMeanStd`), so a fresh
//! normalizer is the identity up to the clip.
//!
//! Robust to one extreme value: once `ROBUST_AFTER` rows are in, each incoming value is
//! clamped to `ROBUST_SIGMAS` standard deviations (at least 1 in the data's own units) of the
//! mean before it is folded in, so a single absurd observation, reward or return moves the
//! statistics by at most a bounded factor instead of by orders of magnitude. Real data sits far
//! inside that band (an expanding component widens it by up to 100x per update).
//!
//! Who owns which statistics:
//! - the **policy** owns one; it is frozen within an iteration (the learner folds in the
//!   batch's observations only after the update) and ships inside every policy snapshot, so
//!   an actor normalizes exactly as the learner did;
//! - the **value net** and the **dynamics model** each own theirs, updated by their trainer
//!   from the data they train on. They are trained continuously by another process and must
//!   not change meaning whenever the learner's statistics move; their snapshots carry them.

use candle_core::{DType, Tensor};

use crate::error::{AlgoError, Result};
use crate::nets::DEVICE;

pub(crate) const VAR_EPS: f64 = 1e-8;
const INITIAL_COUNT: f64 = 1e-4;
/// Rows folded in before incoming values are clamped.
const ROBUST_AFTER: f64 = 100.0;
/// The clamp: this many standard deviations (at least 1 unit) either side of the mean.
const ROBUST_SIGMAS: f64 = 100.0;

#[derive(Debug, PartialEq)]
pub struct RunningNorm {
    /// When false the normalizer is the identity and ignores updates.
    pub enabled: bool,
    pub clip: f64,
    count: f64,
    mean: Vec<f64>,
    var: Vec<f64>,
}

impl Clone for RunningNorm {
    fn clone(&self) -> Self {
        RunningNorm {
            enabled: self.enabled,
            clip: self.clip,
            count: self.count,
            mean: self.mean.clone(),
            var: self.var.clone(),
        }
    }

    /// Reuses the buffers: the trainers keep a copy to restore after every step.
    fn clone_from(&mut self, source: &Self) {
        self.enabled = source.enabled;
        self.clip = source.clip;
        self.count = source.count;
        self.mean.clone_from(&source.mean);
        self.var.clone_from(&source.var);
    }
}

impl RunningNorm {
    pub fn new(dim: usize, enabled: bool, clip: f64) -> Self {
        RunningNorm {
            enabled,
            clip,
            count: INITIAL_COUNT,
            mean: vec![0.0; dim],
            var: vec![1.0; dim],
        }
    }

    /// Rebuilds a normalizer from stored statistics.
    pub fn from_parts(
        enabled: bool,
        clip: f64,
        count: f64,
        mean: Vec<f64>,
        var: Vec<f64>,
    ) -> Result<Self> {
        let ok = mean.len() == var.len()
            && count.is_finite()
            && count > 0.0
            && clip > 0.0
            && mean.iter().chain(&var).all(|x| x.is_finite())
            && var.iter().all(|&v| v >= 0.0);
        if !ok {
            return Err(AlgoError::SnapshotMismatch(
                "bad normalizer statistics".into(),
            ));
        }
        Ok(RunningNorm {
            enabled,
            clip,
            count,
            mean,
            var,
        })
    }

    pub fn dim(&self) -> usize {
        self.mean.len()
    }
    pub fn count(&self) -> f64 {
        self.count
    }
    pub fn mean(&self) -> &[f64] {
        &self.mean
    }
    pub fn var(&self) -> &[f64] {
        &self.var
    }

    /// The standard deviation of dimension `i`.
    pub fn std_at(&self, i: usize) -> f64 {
        (self.var[i] + VAR_EPS).sqrt()
    }

    pub fn std(&self) -> Vec<f64> {
        self.var.iter().map(|v| (v + VAR_EPS).sqrt()).collect()
    }

    /// Folds in `rows` (row-major, `dim` per row). A no-op when disabled.
    pub fn update(&mut self, rows: &[f32]) -> Result<()> {
        let d = self.dim();
        if !rows.len().is_multiple_of(d) {
            return Err(AlgoError::BadShape {
                what: "normalizer rows",
                got: rows.len(),
                expected: rows.len() / d * d,
            });
        }
        if !self.enabled || rows.is_empty() {
            return Ok(());
        }
        if rows.iter().any(|x| !x.is_finite()) {
            return Err(AlgoError::NonFinite {
                what: "normalizer input",
            });
        }
        let n = (rows.len() / d) as f64;
        let total = self.count + n;
        let robust = self.count >= ROBUST_AFTER;
        // column by column, so that an update allocates nothing
        for i in 0..d {
            let (lo, hi) = if robust {
                let band = ROBUST_SIGMAS * self.std_at(i).max(1.0);
                (self.mean[i] - band, self.mean[i] + band)
            } else {
                (f64::NEG_INFINITY, f64::INFINITY)
            };
            let column = || {
                rows.iter()
                    .skip(i)
                    .step_by(d)
                    .map(|&x| (x as f64).clamp(lo, hi))
            };
            let bmean = column().sum::<f64>() / n;
            let bvar = column().map(|x| (x - bmean).powi(2)).sum::<f64>() / n;
            let delta = bmean - self.mean[i];
            self.mean[i] += delta * n / total;
            let m2 = self.var[i] * self.count + bvar * n + delta * delta * self.count * n / total;
            self.var[i] = m2 / total;
        }
        self.count = total;
        Ok(())
    }

    /// The statistics as constant tensors, for use inside graphs.
    pub fn frozen(&self, dtype: DType) -> Result<FrozenNorm> {
        let d = self.dim();
        let std = self.std();
        let t = |v: Vec<f64>| -> Result<Tensor> {
            Ok(Tensor::from_vec(v, (1, d), &DEVICE)?.to_dtype(dtype)?)
        };
        Ok(FrozenNorm {
            enabled: self.enabled,
            clip: self.clip,
            mean: t(self.mean.clone())?,
            std: t(std.clone())?,
            inv_std: t(std.iter().map(|s| 1.0 / s).collect())?,
        })
    }

    /// `norm(x)` of one row in plain f32 arithmetic.
    pub fn normalize_row(&self, x: &[f32], out: &mut [f32]) {
        if !self.enabled {
            out.copy_from_slice(x);
            return;
        }
        let clip = self.clip as f32;
        for (((o, &xi), m), v) in out.iter_mut().zip(x).zip(&self.mean).zip(&self.var) {
            let z = ((xi as f64 - m) / (v + VAR_EPS).sqrt()) as f32;
            *o = z.clamp(-clip, clip);
        }
    }
}

/// A normalizer's statistics as tensors `[1, dim]`.
#[derive(Debug, Clone)]
pub struct FrozenNorm {
    pub enabled: bool,
    pub clip: f64,
    pub mean: Tensor,
    pub std: Tensor,
    pub inv_std: Tensor,
}

impl FrozenNorm {
    /// `clip((x - mean) / std)`; differentiable in `x` (zero gradient where clipped).
    pub fn normalize(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        if !self.enabled {
            return Ok(x.clone());
        }
        x.broadcast_sub(&self.mean)?
            .broadcast_mul(&self.inv_std)?
            .clamp(-self.clip, self.clip)
    }

    /// `norm(x)` and its elementwise derivative `[|z| < clip] / std` (`None`: the identity).
    pub fn normalize_with_grad(&self, x: &Tensor) -> candle_core::Result<(Tensor, Option<Tensor>)> {
        if !self.enabled {
            return Ok((x.clone(), None));
        }
        let z = x.broadcast_sub(&self.mean)?.broadcast_mul(&self.inv_std)?;
        let inside = z.abs()?.lt(self.clip)?.to_dtype(z.dtype())?;
        Ok((
            z.clamp(-self.clip, self.clip)?,
            Some(inside.broadcast_mul(&self.inv_std)?),
        ))
    }

    /// `(x - mean) / std` without the clip.
    pub fn scale(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        if !self.enabled {
            return Ok(x.clone());
        }
        x.broadcast_sub(&self.mean)?.broadcast_mul(&self.inv_std)
    }

    /// `y * std + mean`, the inverse of [`FrozenNorm::scale`].
    pub fn denormalize(&self, y: &Tensor) -> candle_core::Result<Tensor> {
        if !self.enabled {
            return Ok(y.clone());
        }
        y.broadcast_mul(&self.std)?.broadcast_add(&self.mean)
    }

    /// `x / std`: differences of normalized values, without the mean or the clip.
    pub fn scale_difference(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        if !self.enabled {
            return Ok(x.clone());
        }
        x.broadcast_mul(&self.inv_std)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_absurd_value_cannot_move_the_statistics_by_orders_of_magnitude() {
        let mut n = RunningNorm::new(1, true, 10.0);
        let data: Vec<f32> = (0..5000).map(|i| ((i % 7) as f32 - 3.0) * 0.5).collect();
        n.update(&data).unwrap();
        let (mean, std) = (n.mean()[0], n.std_at(0));
        let mut batch = data[..4999].to_vec();
        batch.push(1e30);
        n.update(&batch).unwrap();
        assert!(
            (n.mean()[0] - mean).abs() < 0.05,
            "mean {} -> {}",
            mean,
            n.mean()[0]
        );
        assert!(n.std_at(0) < 2.0 * std, "std {std} -> {}", n.std_at(0));
        // a real shift still moves them: the data widening tenfold
        let wide: Vec<f32> = data.iter().map(|x| x * 10.0 + 5.0).collect();
        n.update(&wide).unwrap();
        assert!(n.std_at(0) > 3.0 * std, "std {std} -> {}", n.std_at(0));
    }

    #[test]
    fn running_stats_match_the_whole_data_at_once() {
        let data: Vec<f32> = (0..300)
            .map(|i| ((i * 7919) % 101) as f32 * 0.1 - 3.0)
            .collect();
        let mut a = RunningNorm::new(3, true, 10.0);
        for chunk in data.chunks(3 * 13) {
            a.update(chunk).unwrap();
        }
        let mut b = RunningNorm::new(3, true, 10.0);
        b.update(&data).unwrap();
        for i in 0..3 {
            let col: Vec<f64> = data.iter().skip(i).step_by(3).map(|&x| x as f64).collect();
            let m = col.iter().sum::<f64>() / col.len() as f64;
            let v = col.iter().map(|x| (x - m).powi(2)).sum::<f64>() / col.len() as f64;
            assert!((a.mean()[i] - m).abs() < 1e-4 && (b.mean()[i] - m).abs() < 1e-4);
            assert!((a.var()[i] - v).abs() < 1e-3 && (b.var()[i] - v).abs() < 1e-3);
        }
    }

    #[test]
    fn normalization_clips_and_matches_the_tensor_path() {
        let mut n = RunningNorm::new(2, true, 1.5);
        n.update(&[0.0, 0.0, 2.0, 4.0]).unwrap();
        let x = [1.0f32, 100.0];
        let mut out = [0f32; 2];
        n.normalize_row(&x, &mut out);
        assert!(out[0].abs() < 1e-3 && out[1] == 1.5);
        let t = Tensor::from_slice(&x, (1, 2), &DEVICE).unwrap();
        let got: Vec<Vec<f32>> = n
            .frozen(DType::F32)
            .unwrap()
            .normalize(&t)
            .unwrap()
            .to_vec2()
            .unwrap();
        assert!((got[0][0] - out[0]).abs() < 1e-6 && got[0][1] == 1.5);
        let fresh = RunningNorm::new(2, true, 10.0);
        fresh.normalize_row(&[0.5, -2.0], &mut out);
        assert!((out[0] - 0.5).abs() < 1e-6 && (out[1] + 2.0).abs() < 1e-6);
    }
}
