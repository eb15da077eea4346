//! The TRPO step (ALGORITHM.md step 6): conjugate gradient on the damped Fisher, the step
//! size from the trust region, and the backtracking line search.

use crate::config::TrpoConfig;
use crate::error::{AlgoError, Result};

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// Solves `A x = b` approximately with `iters` conjugate-gradient iterations from x = 0,
/// stopping early when the squared residual is below `tol`. `avp` is v -> A v.
pub fn conjugate_gradient(
    mut avp: impl FnMut(&[f64]) -> Result<Vec<f64>>,
    b: &[f64],
    iters: usize,
    tol: f64,
) -> Result<Vec<f64>> {
    let mut x = vec![0.0; b.len()];
    let mut r = b.to_vec();
    let mut p = b.to_vec();
    let mut rr = dot(&r, &r);
    for _ in 0..iters {
        if rr < tol {
            break;
        }
        let ap = avp(&p)?;
        let pap = dot(&p, &ap);
        if pap <= 0.0 || !pap.is_finite() {
            break;
        }
        let alpha = rr / pap;
        x.iter_mut().zip(&p).for_each(|(x, p)| *x += alpha * p);
        r.iter_mut().zip(&ap).for_each(|(r, a)| *r -= alpha * a);
        let rr_new = dot(&r, &r);
        let beta = rr_new / rr;
        p.iter_mut().zip(&r).for_each(|(p, r)| *p = r + beta * *p);
        rr = rr_new;
    }
    if x.iter().any(|v| !v.is_finite()) {
        return Err(AlgoError::NonFinite {
            what: "search direction",
        });
    }
    Ok(x)
}

/// The outcome of one TRPO step.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StepOutcome {
    /// Trial j that was accepted (0 = the full step), `None` = theta_old kept.
    pub accepted: Option<usize>,
    /// Trials evaluated.
    pub trials: usize,
    /// Mean KL(pi_old || pi_new) of the accepted trial (0 if none).
    pub kl: f64,
    /// L(theta_new) - L(theta_old) (0 if none).
    pub improvement: f64,
    /// g . (theta_new - theta_old): the first-order prediction of the improvement.
    pub expected_improvement: f64,
    /// beta, the full step's length along x.
    pub beta: f64,
    /// x^T (F + damping) x.
    pub shs: f64,
}

/// The step direction x (with (F + damping I) x = g), its curvature `fx` = (F + damping) x,
/// and the backtracking search: theta = theta_old + backtrack^j beta x,
/// beta = sqrt(2 delta / x^T F x), accepting the first j with mean KL <= delta and
/// L(theta) > L(theta_old). `eval(theta)` returns (L(theta), KL(theta_old || theta)).
pub fn line_search(
    cfg: &TrpoConfig,
    theta_old: &[f64],
    g: &[f64],
    x: &[f64],
    fx: &[f64],
    surrogate_old: f64,
    mut eval: impl FnMut(&[f64]) -> Result<(f64, f64)>,
) -> Result<(Vec<f64>, StepOutcome)> {
    let shs = dot(x, fx);
    let mut out = StepOutcome {
        shs,
        ..StepOutcome::default()
    };
    if !(shs > 0.0 && shs.is_finite()) {
        // g = 0 or a degenerate direction: nothing to do
        return Ok((theta_old.to_vec(), out));
    }
    let beta = (2.0 * cfg.max_kl / shs).sqrt();
    out.beta = beta;
    let mut frac = 1.0;
    for j in 0..cfg.line_search_steps {
        let theta: Vec<f64> = theta_old
            .iter()
            .zip(x)
            .map(|(t, d)| t + frac * beta * d)
            .collect();
        let (l, kl) = eval(&theta)?;
        out.trials = j + 1;
        if l.is_finite() && kl.is_finite() && kl <= cfg.max_kl && l > surrogate_old {
            out.accepted = Some(j);
            out.kl = kl;
            out.improvement = l - surrogate_old;
            out.expected_improvement = frac * beta * dot(g, x);
            return Ok((theta, out));
        }
        frac *= cfg.backtrack;
    }
    Ok((theta_old.to_vec(), out))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn conjugate_gradient_solves_a_small_spd_system() {
        let a = [[4.0, 1.0, 0.5], [1.0, 3.0, 0.2], [0.5, 0.2, 2.0]];
        let b = [1.0, -2.0, 0.5];
        let x = conjugate_gradient(
            |v| {
                Ok((0..3)
                    .map(|i| (0..3).map(|j| a[i][j] * v[j]).sum())
                    .collect())
            },
            &b,
            10,
            1e-20,
        )
        .unwrap();
        for i in 0..3 {
            let ax: f64 = (0..3).map(|j| a[i][j] * x[j]).sum();
            assert!((ax - b[i]).abs() < 1e-10);
        }
    }
}
