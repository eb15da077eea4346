//! The simulator as the model (`mscv.model = "exact"`): what a perfect model's control
//! variate would buy.
//!
//! The imagined rollout steps the task itself from each imagined observation, so s'_{j+1} and
//! r'_j are the real ones a real environment would give; the pathwise term G2 needs their
//! derivatives in (s'_j, a'_j), which come from forward differences of whole environment
//! steps (MuJoCo's `mjd_transitionFD` does the same per MuJoCo step, in its state
//! coordinates; an environment step is `frame_skip` of them, then the observation and the
//! reward, so differencing the step itself gives the Jacobian in the coordinates the policy
//! and the value function see). The value function is still the learned one: only the model
//! is perfect.

use std::sync::Arc;

use crate::error::{AlgoError, Result};

/// Steps the task from observations: the environment as its own model. Implemented by the
/// learner over the real environments (`mscv_envs::Env::reset_to_obs`); the estimator only
/// asks for batches of steps.
pub trait ExactModel: Send + Sync + std::fmt::Debug {
    fn obs_dim(&self) -> usize;
    fn act_dim(&self) -> usize;
    /// One environment step per row from the state observation `s` (`[rows * n]`, row-major)
    /// stands for, with action `a` (`[rows * m]`): the next observations (`[rows * n]`) and
    /// the rewards (`[rows]`). The task's termination does not stop it: a fallen robot steps on.
    fn step(&self, s: &[f64], a: &[f64]) -> Result<(Vec<f64>, Vec<f64>)>;
}

/// A shared exact model.
pub type SharedExactModel = Arc<dyn ExactModel>;

/// Relative step of the forward differences, as `mjd_transitionFD`'s default eps.
const FD_EPS: f64 = 1e-6;

/// One exact step for every row, and with `jacobian` its derivatives: for each row the
/// `(n + 1) x (n + m)` matrix d(s', r) / d(s, a), row-major (outputs s'_0..s'_{n-1}, r).
pub(crate) struct ExactStep {
    pub next: Vec<f64>,
    pub reward: Vec<f64>,
    pub jacobian: Option<Vec<f64>>,
}

pub(crate) fn step(
    model: &dyn ExactModel,
    s: &[f64],
    a: &[f64],
    jacobian: bool,
) -> Result<ExactStep> {
    let (n, m) = (model.obs_dim(), model.act_dim());
    let rows = s.len() / n.max(1);
    if s.len() != rows * n || a.len() != rows * m {
        return Err(AlgoError::BadShape {
            what: "exact model step rows",
            got: a.len(),
            expected: rows * m,
        });
    }
    let (next, reward) = model.step(s, a)?;
    if next.len() != rows * n || reward.len() != rows {
        return Err(AlgoError::BadShape {
            what: "exact model step output",
            got: next.len(),
            expected: rows * n,
        });
    }
    if !jacobian {
        return Ok(ExactStep {
            next,
            reward,
            jacobian: None,
        });
    }
    // every row's n + m perturbed inputs in one call, so the model can spread them over its
    // environments
    let width = n + m;
    let mut ps = Vec::with_capacity(rows * width * n);
    let mut pa = Vec::with_capacity(rows * width * m);
    let mut hs = Vec::with_capacity(rows * width);
    for r in 0..rows {
        let (sr, ar) = (&s[r * n..(r + 1) * n], &a[r * m..(r + 1) * m]);
        for i in 0..width {
            let (mut s1, mut a1) = (sr.to_vec(), ar.to_vec());
            let x = if i < n { &mut s1[i] } else { &mut a1[i - n] };
            let h = FD_EPS * x.abs().max(1.0);
            *x += h;
            ps.extend_from_slice(&s1);
            pa.extend_from_slice(&a1);
            hs.push(h);
        }
    }
    let (pn, pr) = model.step(&ps, &pa)?;
    let mut jac = vec![0.0; rows * (n + 1) * width];
    for r in 0..rows {
        for i in 0..width {
            let q = r * width + i;
            let h = hs[q];
            for o in 0..n {
                jac[(r * (n + 1) + o) * width + i] = (pn[q * n + o] - next[r * n + o]) / h;
            }
            jac[(r * (n + 1) + n) * width + i] = (pr[q] - reward[r]) / h;
        }
    }
    Ok(ExactStep {
        next,
        reward,
        jacobian: Some(jac),
    })
}

/// `J^T g` for every row: the adjoint of (s, a) (`[rows * (n + m)]`) from the adjoint of the
/// step's outputs, `g_next` (`[rows * n]`) and `g_reward` (`[rows]`).
pub(crate) fn transpose_product(
    jac: &[f64],
    g_next: &[f64],
    g_reward: &[f64],
    n: usize,
    m: usize,
) -> Vec<f64> {
    let width = n + m;
    let rows = g_reward.len();
    let mut out = vec![0.0; rows * width];
    for r in 0..rows {
        let o_row = &mut out[r * width..(r + 1) * width];
        for o in 0..=n {
            let g = if o < n {
                g_next[r * n + o]
            } else {
                g_reward[r]
            };
            if g == 0.0 {
                continue;
            }
            let j_row = &jac[(r * (n + 1) + o) * width..(r * (n + 1) + o + 1) * width];
            for (acc, &j) in o_row.iter_mut().zip(j_row) {
                *acc += g * j;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// s' = A s + B a + (s_0^2, 0), r = c.s + d.a + a_0^2.
    #[derive(Debug)]
    struct Toy;

    impl ExactModel for Toy {
        fn obs_dim(&self) -> usize {
            2
        }
        fn act_dim(&self) -> usize {
            1
        }
        fn step(&self, s: &[f64], a: &[f64]) -> Result<(Vec<f64>, Vec<f64>)> {
            let mut next = Vec::new();
            let mut r = Vec::new();
            for (s, a) in s.chunks(2).zip(a) {
                next.push(0.9 * s[0] + 0.1 * s[1] + 0.5 * a + s[0] * s[0]);
                next.push(-0.2 * s[0] + s[1] - a);
                r.push(2.0 * s[0] - s[1] + 0.3 * a + a * a);
            }
            Ok((next, r))
        }
    }

    #[test]
    fn forward_differences_give_the_jacobian_and_its_transpose_product() {
        let (s, a) = ([0.5, -1.0, 2.0, 0.25], [0.1, -0.4]);
        let st = step(&Toy, &s, &a, true).unwrap();
        let jac = st.jacobian.unwrap();
        for (r, (s0, a0)) in [(s[0], a[0]), (s[2], a[1])].into_iter().enumerate() {
            let want = [
                [0.9 + 2.0 * s0, 0.1, 0.5],
                [-0.2, 1.0, -1.0],
                [2.0, -1.0, 0.3 + 2.0 * a0],
            ];
            for (o, row) in want.iter().enumerate() {
                for (i, w) in row.iter().enumerate() {
                    let got = jac[(r * 3 + o) * 3 + i];
                    assert!((got - w).abs() < 1e-5, "row {r} d{o}/d{i}: {got} vs {w}");
                }
            }
        }
        let g = transpose_product(&jac, &[1.0, 2.0, 0.0, 0.0], &[0.5, 1.0], 2, 1);
        let s0 = s[0];
        let want0 = [
            0.9 + 2.0 * s0 + 2.0 * -0.2 + 0.5 * 2.0,
            0.1 + 2.0 - 0.5,
            0.5 - 2.0 + 0.5 * (0.3 + 0.2),
        ];
        for (got, w) in g[..3].iter().zip(want0) {
            assert!((got - w).abs() < 1e-5, "{got} vs {w}");
        }
        assert!((g[5] - (0.3 - 0.8)).abs() < 1e-5, "{}", g[5]);
    }
}
