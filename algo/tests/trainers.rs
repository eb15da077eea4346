//! The model and value trainers: they learn, weigh as Algorithm 2 says, and refuse NaN.

// tests tweak a few fields of the default config, which reads better than struct updates
#![allow(clippy::field_reassign_with_default)]

use candle_core::DType;
use mscv_algo::data::{synthetic_batch, transitions_from_batch, windows_from_batch};
use mscv_algo::policy::PolicyDensity;
use mscv_algo::{AlgoConfig, AlgoError, Learner, ModelTrainer, ValueTrainer};
use rand::{Rng, SeedableRng};

const OBS: usize = 4;
const ACT: usize = 2;

fn data(len: usize) -> (Learner, mscv_types::Batch) {
    let learner = Learner::new(AlgoConfig::default(), OBS, ACT, 0).unwrap();
    let batch = synthetic_batch(learner.policy(), 0, len, 1).unwrap();
    (learner, batch)
}

#[test]
fn the_model_learns_the_multi_step_dynamics() {
    let mut cfg = AlgoConfig::default();
    cfg.model.hidden = vec![64, 64];
    let (_, batch) = data(2000);
    let windows = windows_from_batch(&batch, 4);
    let mut m = ModelTrainer::new(&cfg, OBS, ACT, DType::F32, 3).unwrap();
    m.pretrain(&windows, 1, 64).unwrap();
    let before = m.loss(&windows).unwrap();
    let losses = m.pretrain(&windows, 300, 64).unwrap();
    let after = m.loss(&windows).unwrap();
    println!(
        "model loss {:.4} -> {:.4} (state {:.4} -> {:.4}, reward {:.5} -> {:.5})",
        before.loss,
        after.loss,
        before.state_loss,
        after.state_loss,
        before.reward_loss,
        after.reward_loss
    );
    assert_eq!(losses.len(), 300);
    assert!(after.loss < 0.2 * before.loss);
    // windows of one step train too
    let one = windows_from_batch(&batch, 1);
    assert!(m.train_step(&one).unwrap().loss.is_finite());
}

#[test]
fn importance_weights_are_truncated_and_self_normalized() {
    let cfg = AlgoConfig::default();
    let (learner, batch) = data(300);
    let mut t = transitions_from_batch(&batch);
    let mut v = ValueTrainer::new(&cfg, OBS, DType::F32, 4).unwrap();
    // acted by the current policy: w = 1 everywhere
    let s = v
        .train_step(&t, &PolicyDensity::from_policy(learner.policy()).unwrap())
        .unwrap();
    assert_eq!(s.truncated_fraction, 0.0);
    assert!(
        (s.effective_sample_size - 300.0).abs() < 1.0,
        "{}",
        s.effective_sample_size
    );
    // a behaviour policy far less likely on half of them: those weights hit w_max
    for lp in t.logp.iter_mut().step_by(2) {
        *lp -= 10.0;
    }
    let s = v
        .train_step(&t, &PolicyDensity::from_policy(learner.policy()).unwrap())
        .unwrap();
    assert!((s.truncated_fraction - 0.5).abs() < 1e-9);
    // weights 5 and 1, self-normalized: ESS = (sum w)^2 / sum w^2 = (150*6)^2 / (150*26)
    let ess = (150.0f64 * 6.0).powi(2) / (150.0 * 26.0);
    assert!(
        (s.effective_sample_size - ess).abs() < 1.0,
        "{} vs {ess}",
        s.effective_sample_size
    );
}

#[test]
fn the_on_policy_fit_reduces_the_error_to_the_lambda_returns() {
    let cfg = AlgoConfig::default();
    let (_, mut batch) = data(2000);
    // one-step episodes with a return in the hundreds that is a function of the state: the
    // fit can drive its error to zero, and must cope with the scale
    for t in 0..batch.len() {
        batch.ends[t] = mscv_types::StepEnd {
            boundary: true,
            terminated: true,
        };
        batch.rewards[t] =
            200.0 + 50.0 * (batch.obs[t * OBS] + 0.5 * batch.obs[t * OBS + 1]).tanh();
    }
    batch.bootstrap_obs = batch.obs.clone();
    let mut v = ValueTrainer::new(&cfg, OBS, DType::F32, 5).unwrap();
    let first = v.fit_on_policy(&batch).unwrap();
    let mut last = first.clone();
    for _ in 0..3 {
        last = v.fit_on_policy(&batch).unwrap();
    }
    println!(
        "on-policy value loss {:.3} -> {:.3}, {} Adam steps per fit",
        first.loss, last.loss, first.steps
    );
    assert_eq!(first.steps, 10 * 2000usize.div_ceil(128));
    assert!(last.loss < 0.05 * first.loss);
}

#[test]
fn non_finite_losses_are_refused_and_change_nothing() {
    let cfg = AlgoConfig::default();
    let (learner, batch) = data(200);
    let mut t = transitions_from_batch(&batch);
    let mut v = ValueTrainer::new(&cfg, OBS, DType::F32, 6).unwrap();
    v.train_step(&t, &PolicyDensity::from_policy(learner.policy()).unwrap())
        .unwrap();
    // (checkpoint bytes are not compared: safetensors writes its metadata map in hash order)
    let state = |v: &ValueTrainer| (v.value().snapshot(0).unwrap(), v.adam().clone(), v.updates);
    let before = state(&v);
    t.rewards[3] = f32::NAN;
    assert!(matches!(
        v.train_step(&t, &PolicyDensity::from_policy(learner.policy()).unwrap()),
        Err(AlgoError::NonFinite { .. })
    ));
    assert!(state(&v) == before, "value trainer changed");
    let mut bad = batch.clone();
    bad.rewards[3] = f32::INFINITY;
    assert!(matches!(
        v.fit_on_policy(&bad),
        Err(AlgoError::NonFinite { .. })
    ));
    assert!(state(&v) == before, "value trainer changed");

    let mut m = ModelTrainer::new(&cfg, OBS, ACT, DType::F32, 7).unwrap();
    let mut w = windows_from_batch(&batch, 4);
    m.train_step(&w).unwrap();
    let mstate = |m: &ModelTrainer| (m.model().snapshot(0).unwrap(), m.adam().clone(), m.updates);
    let before = mstate(&m);
    w.rewards[0] = f32::NAN;
    assert!(matches!(m.train_step(&w), Err(AlgoError::NonFinite { .. })));
    // a finite reward whose squared error overflows: a non-finite loss
    let mut w = windows_from_batch(&batch, 4);
    w.rewards[0] = 3e38;
    assert!(matches!(m.train_step(&w), Err(AlgoError::NonFinite { .. })));
    assert!(mstate(&m) == before, "model trainer changed");
    w.obs.pop();
    assert!(matches!(m.train_step(&w), Err(AlgoError::BadShape { .. })));
}

#[test]
fn the_off_policy_td_fit_converges_to_the_value_of_a_chain() {
    // a chain of L steps, reward 1 each, terminated at the end, the state says how many steps
    // are left: V(n) = (1 - gamma^n) / (1 - gamma). Transitions are sampled uniformly as from
    // replay and acted by the current policy (w = 1), so only TD(0) with its target net is
    // tested, against the exact answer
    const L: usize = 20;
    let mut cfg = AlgoConfig::default();
    cfg.gamma = 0.9;
    cfg.value.polyak = 0.9;
    let (learner, _) = data(10);
    let mut pi = mscv_algo::PolicyInference::new(&learner.snapshot().unwrap()).unwrap();
    let state = |n: usize| [n as f32 / L as f32, 0.5, -0.5, 0.25];
    let mut v = ValueTrainer::new(&cfg, OBS, DType::F32, 7).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(8);
    for _ in 0..1500 {
        let mut t = mscv_types::TransitionBatch {
            obs_dim: OBS,
            act_dim: ACT,
            obs: vec![],
            actions: vec![],
            rewards: vec![],
            next_obs: vec![],
            terminated: vec![],
            logp: vec![],
            policy_version: vec![],
        };
        for _ in 0..64 {
            let n = rng.random_range(1..=L);
            let (s, s1) = (state(n), state(n - 1));
            let a = [
                rng.random_range(-1.0f32..1.0),
                rng.random_range(-1.0f32..1.0),
            ];
            t.logp.push(pi.log_prob(&s, &a));
            t.obs.extend(s);
            t.next_obs.extend(s1);
            t.actions.extend(a);
            t.rewards.push(1.0);
            t.terminated.push(n == 1);
            t.policy_version.push(0);
        }
        v.train_step(&t, &PolicyDensity::from_policy(learner.policy()).unwrap())
            .unwrap();
    }
    let obs: Vec<f32> = (1..=L).flat_map(state).collect();
    let got = v.value().predict(&obs).unwrap();
    let truth = |n: usize| (1.0 - 0.9f64.powi(n as i32)) / 0.1;
    let worst = (1..=L)
        .map(|n| (got[n - 1] as f64 - truth(n)).abs())
        .fold(0.0, f64::max);
    println!("chain values {got:?}, worst error {worst:.3}");
    // the far end is reached only through L bootstraps; the kink at the terminal end is
    // what a small tanh net smooths over (~0.6 there)
    assert!((got[L - 1] as f64 - truth(L)).abs() < 0.3, "{got:?}");
    assert!(worst < 1.0, "worst error {worst}");
}
