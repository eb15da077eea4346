//! Data helpers for in-process wiring, tests and benchmarks: model windows and value
//! transitions cut from an on-policy [`Batch`] (what replay serves in the distributed
//! system), and a synthetic batch with an environment's shapes.

use mscv_types::{Batch, StepEnd, TransitionBatch, WindowBatch};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use crate::error::Result;
use crate::policy::{GaussianPolicy, PolicyInference};

/// Every window of `k` consecutive steps of `batch` that stays inside one trajectory.
pub fn windows_from_batch(batch: &Batch, k: usize) -> WindowBatch {
    let (n, m) = (batch.obs_dim, batch.act_dim);
    let left = batch.steps_left();
    let bi = batch.boundary_indices();
    let mut w = WindowBatch {
        k,
        obs_dim: n,
        act_dim: m,
        ..WindowBatch::default()
    };
    for (t, &l) in left.iter().enumerate() {
        if l < k {
            continue;
        }
        for j in 0..k {
            w.obs.extend_from_slice(batch.obs_at(t + j));
        }
        w.obs.extend_from_slice(batch.next_obs_at(t + k - 1, &bi));
        w.actions
            .extend_from_slice(&batch.actions[t * m..(t + k) * m]);
        w.rewards.extend_from_slice(&batch.rewards[t..t + k]);
    }
    w
}

/// Every step of `batch` as a transition (s, a, r, s', terminated, logp_behaviour).
pub fn transitions_from_batch(batch: &Batch) -> TransitionBatch {
    let bi = batch.boundary_indices();
    let mut tb = TransitionBatch {
        obs_dim: batch.obs_dim,
        act_dim: batch.act_dim,
        obs: batch.obs.clone(),
        actions: batch.actions.clone(),
        rewards: batch.rewards.clone(),
        logp: batch.logp.clone(),
        ..TransitionBatch::default()
    };
    for t in 0..batch.len() {
        tb.next_obs.extend_from_slice(batch.next_obs_at(t, &bi));
        tb.terminated.push(batch.ends[t].terminated);
        tb.policy_version.push(batch.policy_version);
    }
    tb
}

/// A batch of `len` steps acted by `policy` in a made-up smooth linear system with
/// episodes of 20..400 steps (70% terminated, the rest truncated, the last one cut by the
/// batch size): an environment's shapes without an environment.
pub fn synthetic_batch(
    policy: &GaussianPolicy,
    version: u64,
    len: usize,
    seed: u64,
) -> Result<Batch> {
    let (n, m) = (policy.obs_dim(), policy.act_dim());
    let mut inf = PolicyInference::new(&policy.snapshot(version)?)?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut b = Batch::new(version, n, m);
    let mut s: Vec<f32> = (0..n)
        .map(|_| rng.sample::<f32, _>(StandardNormal) * 0.5)
        .collect();
    let mut left = rng.random_range(20..400);
    let (mut a, mut eps) = (vec![0f32; m], vec![0f32; m]);
    for t in 0..len {
        let logp = inf.sample(&s, &mut rng, &mut a, &mut eps);
        b.obs.extend_from_slice(&s);
        b.noise.extend_from_slice(&eps);
        b.actions.extend_from_slice(&a);
        b.logp.push(logp);
        let r = 1.0 - 0.01 * a.iter().map(|x| x * x).sum::<f32>() + 0.1 * s[0];
        b.rewards.push(r);
        let next: Vec<f32> = (0..n)
            .map(|i| {
                0.95 * s[i]
                    + 0.1 * a[i % m]
                    + 0.05 * s[(i + 1) % n]
                    + 0.05 * rng.sample::<f32, _>(StandardNormal)
            })
            .collect();
        left -= 1;
        let last = t + 1 == len;
        if left == 0 || last {
            let terminated = left == 0 && rng.random_bool(0.7);
            b.ends.push(StepEnd {
                boundary: true,
                terminated,
            });
            b.bootstrap_obs.extend_from_slice(&next);
            if left == 0 {
                b.episode_returns.push(0.0);
                b.episode_lengths.push(0);
                s = (0..n)
                    .map(|_| rng.sample::<f32, _>(StandardNormal) * 0.5)
                    .collect();
                left = rng.random_range(20..400);
            } else {
                s = next;
            }
        } else {
            b.ends.push(StepEnd::default());
            s = next;
        }
    }
    Ok(b)
}
