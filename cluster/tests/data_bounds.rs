//! Replay's default data bounds against real data: every task stepped by the widest policy the
//! snapshot checks allow (`log_std` at its bound of 2, a mean that reaches past the action
//! range), through the real actor, into a replay with the default bounds. Nothing may be
//! refused as out of bounds: the bounds are there for data no task and no policy makes.

use mscv_actor::RolloutWorker;
use mscv_algo::{AlgoConfig, Learner, PolicyInference};
use mscv_envs::{EnvBuilder, EnvId};
use mscv_replay::{RejectReason, Replay, ReplayConfig};

fn widest_policy(env: EnvId, seed: u64) -> PolicyInference {
    let mut a = AlgoConfig::default();
    a.policy.log_std_init = 2.0;
    a.policy.output_gain = 3.0;
    let learner = Learner::new(a, env.obs_dim(), env.act_dim(), seed).unwrap();
    PolicyInference::new(&learner.snapshot().unwrap()).unwrap()
}

#[test]
fn the_default_bounds_refuse_nothing_that_a_task_and_a_policy_make() {
    for env in EnvId::ALL {
        let mut replay = Replay::new(ReplayConfig {
            capacity_steps: 1_000_000,
            ..ReplayConfig::new(env.obs_dim(), env.act_dim())
        })
        .unwrap();
        let mut worker = RolloutWorker::new(&EnvBuilder::new(env), 4, 1, 7, 0, 200).unwrap();
        let mut policy = widest_policy(env, 11);
        let mut segments = Vec::new();
        for _ in 0..1500 {
            worker.step(&mut policy, &mut |s| segments.push(s)).unwrap();
        }
        worker.flush(&mut |s| segments.push(s));
        let (mut worst_reward, mut worst_obs) = (0f32, 0f32);
        for s in segments {
            worst_reward = s.rewards.iter().fold(worst_reward, |w, r| w.max(r.abs()));
            worst_obs = s.obs.iter().fold(worst_obs, |w, x| w.max(x.abs()));
            if let Err(e) = replay.insert(s) {
                panic!("{env:?}: real data refused: {} ({})", e.reason, e.detail);
            }
        }
        let stats = replay.stats();
        assert_eq!(stats.rejected(RejectReason::OutOfBounds), 0);
        assert!(stats.steps >= 6000, "{env:?}: {} steps", stats.steps);
        eprintln!("{env:?}: max |reward| {worst_reward:.1}, max |obs| {worst_obs:.1}");
    }
}
