//! The dynamic rollout (ALGORITHM.md step 3): k and eta from the covariance of A^ with the
//! imagined advantages A-bar^(k), under the paper's rule or the variance-optimal one.
//!
//! A pure function of two sets of vectors, kept apart from the tensors and the model so that
//! the rule can be read, and tested, on its own.

use super::host::mean;
use crate::config::EtaRule;

/// Population covariance.
pub fn covariance(x: &[f64], y: &[f64]) -> f64 {
    let (mx, my) = (mean(x), mean(y));
    x.iter()
        .zip(y)
        .map(|(a, b)| (a - mx) * (b - my))
        .sum::<f64>()
        / x.len().max(1) as f64
}

/// Population variance.
pub fn variance(x: &[f64]) -> f64 {
    covariance(x, x)
}

/// The outcome of the dynamic rollout (ALGORITHM.md step 3).
#[derive(Debug, Clone, PartialEq)]
pub struct KSelection {
    /// The chosen k (k_max when no k passes the test, for reporting; with
    /// `mscv.control_variate = false`, the k the test chose although eta is 0).
    pub k: usize,
    pub eta: f64,
    /// Cov(A^, A-bar^(k)) for k = 1..=k_max.
    pub cov: Vec<f64>,
    /// corr(A^, A-bar^(k)) for k = 1..=k_max.
    pub corr: Vec<f64>,
}

/// The paper's rule: the largest k with Cov(A^(k), A-bar^(k)) > 0 and eta = 1; none: eta = 0.
/// `a_hat[k-1]` and `a_bar[k-1]` belong to rollout length k. `fixed` skips the test: that k,
/// eta = 1. See [`select`] for the rule of `mscv.eta_rule`.
pub fn select_k(a_hat: &[&[f64]], a_bar: &[Vec<f64>], fixed: Option<usize>) -> KSelection {
    select(a_hat, a_bar, fixed, EtaRule::Paper)
}

/// k and eta by `rule` ([`EtaRule`]); `fixed` fixes k (and, for the paper's rule, eta = 1).
pub fn select(
    a_hat: &[&[f64]],
    a_bar: &[Vec<f64>],
    fixed: Option<usize>,
    rule: EtaRule,
) -> KSelection {
    let cov: Vec<f64> = a_hat
        .iter()
        .zip(a_bar)
        .map(|(h, b)| covariance(h, b))
        .collect();
    let corr: Vec<f64> = a_hat
        .iter()
        .zip(a_bar)
        .zip(&cov)
        .map(|((h, b), c)| c / (variance(h) * variance(b)).sqrt().max(1e-300))
        .collect();
    let k_max = a_bar.len();
    // eta* = Cov / Var(A-bar), clipped to [0, 1]
    let optimal = |k: usize| (cov[k - 1] / variance(&a_bar[k - 1]).max(1e-300)).clamp(0.0, 1.0);
    let (k, eta) = match (rule, fixed) {
        (EtaRule::Paper, Some(k)) => (k, 1.0),
        (EtaRule::Paper, None) => match (1..=k_max).rev().find(|&k| cov[k - 1] > 0.0) {
            Some(k) => (k, 1.0),
            None => (k_max, 0.0),
        },
        (EtaRule::Optimal, Some(k)) => (k, optimal(k)),
        (EtaRule::Optimal, None) => {
            let best = (1..=k_max)
                .filter(|&k| cov[k - 1] > 0.0)
                .max_by(|&a, &b| corr[a - 1].total_cmp(&corr[b - 1]));
            match best {
                Some(k) => (k, optimal(k)),
                None => (k_max, 0.0),
            }
        }
    };
    KSelection { k, eta, cov, corr }
}

#[cfg(test)]
mod selection_tests {
    use super::*;

    #[test]
    fn the_optimal_eta_minimizes_the_signal_variance_and_the_paper_rule_may_not() {
        // A^ = b + noise with Var(b) large: Cov > 0 but below Var(A-bar) / 2, where eta = 1
        // adds variance
        let b: Vec<f64> = (0..400)
            .map(|i| ((i * 37 % 101) as f64 - 50.0) * 0.1)
            .collect();
        let noise: Vec<f64> = (0..400)
            .map(|i| ((i * 53 % 97) as f64 - 48.0) * 0.1)
            .collect();
        let a_hat: Vec<f64> = b.iter().zip(&noise).map(|(x, n)| 0.3 * x + n).collect();
        let bars = vec![b.clone()];
        let paper = select(&[&a_hat], &bars, None, EtaRule::Paper);
        let best = select(&[&a_hat], &bars, None, EtaRule::Optimal);
        assert_eq!(paper.eta, 1.0);
        assert!((best.eta - 0.3).abs() < 0.05, "eta* = {}", best.eta);
        let var_with = |eta: f64| {
            variance(
                &a_hat
                    .iter()
                    .zip(&b)
                    .map(|(h, x)| h - eta * x)
                    .collect::<Vec<_>>(),
            )
        };
        assert!(
            var_with(1.0) > variance(&a_hat),
            "eta = 1 raises the variance here"
        );
        for d in [-0.05, 0.05] {
            assert!(var_with(best.eta) <= var_with(best.eta + d));
        }
        // no positive covariance: no control variate
        let neg: Vec<f64> = b.iter().map(|x| -x).collect();
        assert_eq!(select(&[&a_hat], &[neg], None, EtaRule::Optimal).eta, 0.0);
        // of two rollout lengths, the better correlated one
        let sel = select(
            &[&a_hat, &a_hat],
            &[b.clone(), noise.clone()],
            None,
            EtaRule::Optimal,
        );
        assert_eq!(sel.k, 2, "corr {:?}", sel.corr);
    }
}
