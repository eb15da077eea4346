//! Learning signals on a [`Batch`] in trajectory order (ALGORITHM.md step 1).
//!
//! All three use `v_next[t]`, the value of the state after step t: `V(s_{t+1})` inside a
//! trajectory, `V(bootstrap_obs)` at a boundary that is not a termination (time-limit
//! truncation or a cut segment), and 0 after a termination.

use mscv_types::{Batch, StepEnd};

use crate::error::{AlgoError, Result, ensure_all_finite};

/// V(s_t) and V(s_{t+1}) (0 after termination) for every step of a batch.
#[derive(Debug, Clone, PartialEq)]
pub struct StepValues {
    pub v: Vec<f64>,
    pub v_next: Vec<f64>,
}

/// Checks a batch's sizes and finiteness and that it ends on a boundary.
pub fn check_batch(b: &Batch, obs_dim: usize, act_dim: usize) -> Result<()> {
    let len = b.len();
    if len == 0 {
        return Err(AlgoError::Empty("batch"));
    }
    if b.obs_dim != obs_dim || b.act_dim != act_dim {
        return Err(AlgoError::BadShape {
            what: "batch obs_dim/act_dim",
            got: b.obs_dim * 1000 + b.act_dim,
            expected: obs_dim * 1000 + act_dim,
        });
    }
    let boundaries = b.ends.iter().filter(|e| e.boundary).count();
    let shapes: [(&'static str, usize, usize); 6] = [
        ("batch obs", b.obs.len(), len * obs_dim),
        ("batch noise", b.noise.len(), len * act_dim),
        ("batch actions", b.actions.len(), len * act_dim),
        ("batch logp", b.logp.len(), len),
        ("batch ends", b.ends.len(), len),
        (
            "batch bootstrap_obs",
            b.bootstrap_obs.len(),
            boundaries * obs_dim,
        ),
    ];
    crate::error::check_shapes(&shapes)?;
    if !b.ends[len - 1].boundary {
        return Err(AlgoError::BadShape {
            what: "batch ends (last step must be a boundary)",
            got: 0,
            expected: 1,
        });
    }
    for (what, v) in [
        ("batch obs", &b.obs),
        ("batch noise", &b.noise),
        ("batch actions", &b.actions),
        ("batch logp", &b.logp),
        ("batch rewards", &b.rewards),
        ("batch bootstrap_obs", &b.bootstrap_obs),
    ] {
        ensure_all_finite(what, v)?;
    }
    Ok(())
}

/// GAE(gamma, lambda): delta_t = r_t + gamma v_next_t - v_t,
/// A_t = delta_t + gamma lambda A_{t+1}, the recursion cut at every boundary.
pub fn gae(
    rewards: &[f32],
    ends: &[StepEnd],
    sv: &StepValues,
    gamma: f64,
    lambda: f64,
) -> Vec<f64> {
    let mut adv = vec![0.0; rewards.len()];
    let mut next = 0.0;
    for t in (0..rewards.len()).rev() {
        if ends[t].boundary {
            next = 0.0;
        }
        let delta = rewards[t] as f64 + gamma * sv.v_next[t] - sv.v[t];
        next = delta + gamma * lambda * next;
        adv[t] = next;
    }
    adv
}

/// The discounted return to the end of each step's trajectory, bootstrapped with v_next at a
/// boundary (which is 0 after a termination): the `full` signal is this minus V(s_t).
pub fn discounted_returns(
    rewards: &[f32],
    ends: &[StepEnd],
    sv: &StepValues,
    gamma: f64,
) -> Vec<f64> {
    let mut ret = vec![0.0; rewards.len()];
    let mut next = 0.0;
    for t in (0..rewards.len()).rev() {
        if ends[t].boundary {
            next = sv.v_next[t];
        }
        next = rewards[t] as f64 + gamma * next;
        ret[t] = next;
    }
    ret
}

/// Q^_k(s_t, a_t) = sum_{j<k'} gamma^j r_{t+j} + gamma^{k'} v_next_{t+k'-1}, with
/// k' = min(k, steps left in the trajectory) (section 4).
pub fn kstep_returns(
    rewards: &[f32],
    steps_left: &[usize],
    sv: &StepValues,
    gamma: f64,
    k: usize,
) -> Vec<f64> {
    (0..rewards.len())
        .map(|t| {
            let kk = k.min(steps_left[t]);
            let mut q = 0.0;
            let mut g = 1.0;
            for j in 0..kk {
                q += g * rewards[t + j] as f64;
                g *= gamma;
            }
            q + g * sv.v_next[t + kk - 1]
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ends(flags: &[(bool, bool)]) -> Vec<StepEnd> {
        flags
            .iter()
            .map(|&(boundary, terminated)| StepEnd {
                boundary,
                terminated,
            })
            .collect()
    }

    /// A_t = sum_l (gamma lambda)^l delta_{t+l}, summed within the trajectory: the definition,
    /// with no recursion.
    fn gae_by_definition(r: &[f32], e: &[StepEnd], sv: &StepValues, g: f64, l: f64) -> Vec<f64> {
        let left = steps_left(e);
        (0..r.len())
            .map(|t| {
                (0..left[t])
                    .map(|j| {
                        let delta = r[t + j] as f64 + g * sv.v_next[t + j] - sv.v[t + j];
                        (g * l).powi(j as i32) * delta
                    })
                    .sum()
            })
            .collect()
    }

    fn steps_left(e: &[StepEnd]) -> Vec<usize> {
        let mut b = mscv_types::Batch::new(0, 1, 1);
        b.ends = e.to_vec();
        b.rewards = vec![0.0; e.len()];
        b.steps_left()
    }

    #[test]
    fn gae_matches_the_definition_across_boundaries() {
        let e = ends(&[
            (false, false),
            (false, false),
            (true, true),
            (false, false),
            (true, false),
            (true, false),
            (false, false),
            (false, false),
            (false, false),
            (true, true),
        ]);
        let n = e.len();
        let r: Vec<f32> = (0..n).map(|i| (i as f32 * 1.7).sin()).collect();
        let v: Vec<f64> = (0..n).map(|i| (i as f64 * 0.9).cos()).collect();
        let v_next: Vec<f64> = (0..n)
            .map(|t| {
                if e[t].terminated {
                    0.0
                } else if e[t].boundary {
                    0.37 * t as f64
                } else {
                    v[t + 1]
                }
            })
            .collect();
        let sv = StepValues { v, v_next };
        for (g, l) in [(0.995, 0.97), (0.9, 0.0), (1.0, 1.0)] {
            let a = gae(&r, &e, &sv, g, l);
            let b = gae_by_definition(&r, &e, &sv, g, l);
            for (x, y) in a.iter().zip(&b) {
                assert!((x - y).abs() < 1e-12, "{x} vs {y}");
            }
        }
        // lambda = 1 is the discounted return minus V
        let a = gae(&r, &e, &sv, 0.9, 1.0);
        let ret = discounted_returns(&r, &e, &sv, 0.9);
        for t in 0..n {
            assert!((a[t] - (ret[t] - sv.v[t])).abs() < 1e-12);
        }
        // k large enough is the full return; k = 1 is the one-step target
        let left = steps_left(&e);
        let q = kstep_returns(&r, &left, &sv, 0.9, 100);
        let q1 = kstep_returns(&r, &left, &sv, 0.9, 1);
        for t in 0..n {
            assert!((q[t] - ret[t]).abs() < 1e-12);
            assert!((q1[t] - (r[t] as f64 + 0.9 * sv.v_next[t])).abs() < 1e-12);
        }
    }
}
