//! Deterministic-policy evaluation: the mean action, no noise, whole episodes on a separate
//! environment, so that it never disturbs the training environments' streams.

use mscv_algo::{PolicyInference, PolicySnapshot};
use mscv_envs::EnvBuilder;

use crate::Error;

/// Mean undiscounted return of `episodes` episodes of the deterministic policy, the i-th reset
/// with seed `seed + i`.
pub fn evaluate(
    builder: &EnvBuilder,
    snapshot: &PolicySnapshot,
    episodes: usize,
    seed: u64,
) -> Result<f64, Error> {
    let mut env = builder.build()?;
    let mut policy = PolicyInference::new(snapshot)?;
    let (n, m) = (env.spec().obs_dim, env.spec().act_dim);
    let mut obs = vec![0f32; n];
    let mut act = vec![0f32; m];
    let mut act64 = vec![0f64; m];
    let mut total = 0.0;
    for i in 0..episodes {
        env.reset(Some(seed.wrapping_add(i as u64)));
        loop {
            for (o, &x) in obs.iter_mut().zip(env.obs()) {
                *o = x as f32;
            }
            policy.mean(&obs, &mut act);
            for (d, &a) in act64.iter_mut().zip(&act) {
                *d = a as f64;
            }
            let out = env.step(&act64)?;
            total += out.reward;
            if out.terminated || out.truncated {
                break;
            }
        }
    }
    Ok(total / episodes.max(1) as f64)
}
