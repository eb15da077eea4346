//! `VecEnv` gives exactly the trajectories of independent single environments.

use mscv_envs::{Env, EnvBuilder, EnvId, VecEnv, env_rng};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Everything one step of N environments produces.
#[derive(Debug, PartialEq)]
struct Row {
    obs: Vec<f64>,
    final_obs: Vec<Option<Vec<f64>>>,
    rewards: Vec<f64>,
    terminated: Vec<bool>,
    truncated: Vec<bool>,
    finished: Vec<Option<(f64, usize)>>,
}

/// A reproducible action batch, some of it out of range.
fn actions(rng: &mut ChaCha8Rng, n: usize) -> Vec<f64> {
    (0..n).map(|_| rng.random_range(-1.5..1.5)).collect()
}

/// N single environments driven as a `VecEnv` drives its own: reset from `env_rng(seed, i)`,
/// auto-reset from the same stream.
fn reference(builder: &EnvBuilder, n: usize, seed: u64, steps: usize) -> Vec<Row> {
    let mut envs: Vec<(Env, ChaCha8Rng, f64, usize)> = (0..n)
        .map(|i| {
            let mut env = builder.build().unwrap();
            let mut rng = env_rng(seed, i);
            env.reset_with_rng(&mut rng);
            (env, rng, 0.0, 0)
        })
        .collect();
    let act_dim = envs[0].0.spec().act_dim;
    let mut action_rng = ChaCha8Rng::seed_from_u64(seed ^ 0xac71);
    let mut rows = Vec::new();
    for _ in 0..steps {
        let batch = actions(&mut action_rng, n * act_dim);
        let mut row = Row {
            obs: vec![],
            final_obs: vec![],
            rewards: vec![],
            terminated: vec![],
            truncated: vec![],
            finished: vec![],
        };
        for (i, (env, rng, ret, len)) in envs.iter_mut().enumerate() {
            let outcome = env.step(&batch[i * act_dim..(i + 1) * act_dim]).unwrap();
            *ret += outcome.reward;
            *len += 1;
            row.rewards.push(outcome.reward);
            row.terminated.push(outcome.terminated);
            row.truncated.push(outcome.truncated);
            if outcome.done() {
                row.final_obs.push(Some(env.obs().to_vec()));
                row.finished.push(Some((*ret, *len)));
                (*ret, *len) = (0.0, 0);
                env.reset_with_rng(rng);
            } else {
                row.final_obs.push(None);
                row.finished.push(None);
            }
            row.obs.extend_from_slice(env.obs());
        }
        rows.push(row);
    }
    rows
}

fn vectorized(builder: &EnvBuilder, n: usize, threads: usize, seed: u64, steps: usize) -> Vec<Row> {
    let mut vec_env = VecEnv::new(builder, n, threads, seed).unwrap();
    assert_eq!(vec_env.threads(), threads);
    let (act_dim, obs_dim) = (vec_env.spec().act_dim, vec_env.spec().obs_dim);
    let mut action_rng = ChaCha8Rng::seed_from_u64(seed ^ 0xac71);
    let mut rows = Vec::new();
    for _ in 0..steps {
        let batch = actions(&mut action_rng, n * act_dim);
        vec_env.step(&batch).unwrap();
        let done = |i: usize| vec_env.terminated()[i] || vec_env.truncated()[i];
        rows.push(Row {
            obs: vec_env.obs().to_vec(),
            final_obs: (0..n)
                .map(|i| {
                    done(i).then(|| vec_env.final_obs()[i * obs_dim..(i + 1) * obs_dim].to_vec())
                })
                .collect(),
            rewards: vec_env.rewards().to_vec(),
            terminated: vec_env.terminated().to_vec(),
            truncated: vec_env.truncated().to_vec(),
            finished: (0..n)
                .map(|i| {
                    done(i).then(|| (vec_env.finished_returns()[i], vec_env.finished_lengths()[i]))
                })
                .collect(),
        });
        // the running counters match the env's own step count
        for i in 0..n {
            assert_eq!(vec_env.episode_lengths()[i], vec_env.env(i).elapsed_steps());
        }
    }
    rows
}

/// Compares with `to_bits` semantics: `PartialEq` on `f64` would also do, as no value is NaN.
fn assert_same(id: EnvId, threads: usize, ours: &[Row], reference: &[Row]) {
    for (t, (a, b)) in ours.iter().zip(reference).enumerate() {
        assert_eq!(
            a, b,
            "{id} with {threads} threads differs from single envs at step {t}"
        );
    }
}

#[test]
fn two_threads_give_the_trajectories_of_single_envs_with_the_same_seeds() {
    for (id, limit) in [
        (EnvId::Hopper, 1000),
        (EnvId::Ant, 1000),
        (EnvId::Reacher, 50),
        (EnvId::Swimmer, 40),
    ] {
        let builder = EnvBuilder::new(id).max_episode_steps(limit);
        let reference = reference(&builder, 6, 42, 120);
        let ends: usize = reference
            .iter()
            .map(|r| r.finished.iter().flatten().count())
            .sum();
        assert!(ends > 0, "{id}: the test should cover auto-resets");
        for threads in [1, 2] {
            assert_same(
                id,
                threads,
                &vectorized(&builder, 6, threads, 42, 120),
                &reference,
            );
        }
    }
}

#[test]
fn reset_restarts_every_env_from_its_stream() {
    let builder = EnvBuilder::new(EnvId::HalfCheetah);
    let mut vec_env = VecEnv::new(&builder, 3, 2, 7).unwrap();
    let first = vec_env.obs().to_vec();
    vec_env.step(&[0.2; 18]).unwrap();
    assert!(vec_env.episode_returns().iter().all(|&r| r != 0.0));
    vec_env.reset(7);
    assert_eq!(vec_env.obs(), &first[..]);
    assert!(vec_env.episode_returns().iter().all(|&r| r == 0.0));
    // environments differ from each other
    let d = vec_env.spec().obs_dim;
    assert_ne!(first[..d], first[d..2 * d]);
}
