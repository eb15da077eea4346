//! How much a policy-gradient estimate can be trusted: agreement between independent estimates
//! of the same gradient (the control-variate study, and `gradient_splits` per iteration).
//!
//! For estimates v_1..v_n of one expectation, the noise-to-signal ratio of their mean is
//! sum_j Var(v_.j) / n / |mean|^2; a direction with noise-to-signal r has an expected cosine of
//! about 1 / sqrt(1 + r) to the true one, which is what makes it comparable across estimators
//! and batch sizes.

pub fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// cos(a, b); 0 when either is zero.
pub fn cosine(a: &[f64], b: &[f64]) -> f64 {
    let d = (dot(a, a) * dot(b, b)).sqrt();
    if d > 0.0 { dot(a, b) / d } else { 0.0 }
}

pub fn mean(vs: &[Vec<f64>]) -> Vec<f64> {
    let mut m = vec![0.0; vs.first().map_or(0, Vec::len)];
    for v in vs {
        m.iter_mut()
            .zip(v)
            .for_each(|(s, x)| *s += x / vs.len() as f64);
    }
    m
}

/// Agreement of n >= 2 independent estimates of one vector.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Agreement {
    /// Mean over i of cos(v_i, mean of the others): one estimate against a reference made of
    /// the n - 1 others.
    pub loo_cos: f64,
    /// Its standard error over i.
    pub loo_cos_se: f64,
    /// sum_j Var(v_.j) / |mean v|^2: the noise-to-signal ratio of one estimate.
    pub noise_to_signal: f64,
}

pub fn agreement(vs: &[Vec<f64>]) -> Agreement {
    let n = vs.len();
    assert!(n >= 2, "agreement needs at least two estimates");
    let m = mean(vs);
    let coss: Vec<f64> = vs
        .iter()
        .map(|v| {
            let others: Vec<f64> = m
                .iter()
                .zip(v)
                .map(|(m, x)| (m * n as f64 - x) / (n - 1) as f64)
                .collect();
            cosine(v, &others)
        })
        .collect();
    let loo_cos = coss.iter().sum::<f64>() / n as f64;
    let loo_cos_se =
        (coss.iter().map(|c| (c - loo_cos).powi(2)).sum::<f64>() / ((n - 1) * n) as f64).sqrt();
    let var: f64 = vs
        .iter()
        .map(|v| v.iter().zip(&m).map(|(x, m)| (x - m).powi(2)).sum::<f64>())
        .sum::<f64>()
        / (n - 1) as f64;
    let signal = dot(&m, &m);
    Agreement {
        loo_cos,
        loo_cos_se,
        noise_to_signal: if signal > 0.0 {
            var / signal
        } else {
            f64::INFINITY
        },
    }
}

/// Per-iteration gradient quality from disjoint sub-batches of one batch (`gradient_splits`).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct GradientQuality {
    /// Sub-batches the batch was split into (whole trajectories each).
    pub splits: usize,
    /// Mean cos(sub-batch estimate, whole-batch estimate), of g and of the search direction x.
    pub cos_g_split: f64,
    pub cos_x_split: f64,
    /// Noise-to-signal ratio of the whole batch's g and x: the sub-batches' spread divided by
    /// the number of splits, over the squared norm of their mean.
    pub nsr_g: f64,
    pub nsr_x: f64,
}

impl GradientQuality {
    /// NaN measures when fewer than two sub-batches could be estimated.
    pub fn from_splits(g: &[f64], x: &[f64], gs: &[Vec<f64>], xs: &[Vec<f64>]) -> Self {
        let n = gs.len();
        if n < 2 {
            return GradientQuality {
                splits: n,
                cos_g_split: f64::NAN,
                cos_x_split: f64::NAN,
                nsr_g: f64::NAN,
                nsr_x: f64::NAN,
            };
        }
        let mean_cos = |full: &[f64], vs: &[Vec<f64>]| {
            vs.iter().map(|v| cosine(v, full)).sum::<f64>() / vs.len() as f64
        };
        GradientQuality {
            splits: n,
            cos_g_split: mean_cos(g, gs),
            cos_x_split: mean_cos(x, xs),
            nsr_g: agreement(gs).noise_to_signal / n as f64,
            nsr_x: agreement(xs).noise_to_signal / n as f64,
        }
    }

    pub fn metrics(&self) -> Vec<(String, f64)> {
        vec![
            ("quality/splits".into(), self.splits as f64),
            ("quality/cos_g_split".into(), self.cos_g_split),
            ("quality/cos_x_split".into(), self.cos_x_split),
            ("quality/nsr_g".into(), self.nsr_g),
            ("quality/nsr_x".into(), self.nsr_x),
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// Estimates truth + N(0, s^2 I) in d dimensions have noise-to-signal d s^2 / |truth|^2,
    /// and a leave-one-out cosine near 1 / sqrt((1 + r)(1 + r / (n - 1))).
    #[test]
    fn agreement_recovers_known_noise() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let (d, n, s) = (400, 200, 0.1);
        let truth: Vec<f64> = (0..d)
            .map(|i| if i % 2 == 0 { 0.1 } else { -0.1 })
            .collect();
        let vs: Vec<Vec<f64>> = (0..n)
            .map(|_| {
                truth
                    .iter()
                    .map(|t| {
                        let z: f64 = (0..12).map(|_| rng.random::<f64>()).sum::<f64>() - 6.0;
                        t + s * z
                    })
                    .collect()
            })
            .collect();
        let a = agreement(&vs);
        let r = d as f64 * s * s / dot(&truth, &truth);
        assert!((a.noise_to_signal / r - 1.0).abs() < 0.05, "{a:?} vs {r}");
        let expect = 1.0 / ((1.0 + r) * (1.0 + r / (n - 1) as f64)).sqrt();
        assert!((a.loo_cos - expect).abs() < 0.02, "{a:?} vs {expect}");
        assert!(cosine(&mean(&vs), &truth) > 0.99);
    }

    #[test]
    fn one_split_gives_nan_measures_not_a_panic() {
        let q = GradientQuality::from_splits(&[1.0], &[1.0], &[vec![1.0]], &[vec![1.0]]);
        assert_eq!(q.splits, 1);
        assert!(q.cos_g_split.is_nan() && q.nsr_x.is_nan());
    }

    #[test]
    fn cosine_of_zero_is_zero() {
        assert_eq!(cosine(&[0.0, 0.0], &[1.0, 2.0]), 0.0);
        assert!((cosine(&[1.0, 0.0], &[2.0, 0.0]) - 1.0).abs() < 1e-15);
    }
}
