//! Validation by effect: every poisoned snapshot is refused with what failed named, and every
//! snapshot the trainers themselves make is accepted.

use candle_core::DType;
use mscv_algo::data::{synthetic_batch, transitions_from_batch, windows_from_batch};
use mscv_algo::policy::PolicyDensity;
use mscv_algo::probe::{LOG_STD_MAX, LOG_STD_MIN};
use mscv_algo::{
    AlgoConfig, Learner, ModelSnapshot, ModelTrainer, PolicySnapshot, ValueSnapshot, ValueTrainer,
};

const OBS: usize = 6;
const ACT: usize = 2;

fn cfg() -> AlgoConfig {
    let mut c = AlgoConfig::default();
    c.model.hidden = vec![32, 32];
    c
}

/// Snapshots of trained networks, so that the normalizers are not the identity.
fn trained() -> (PolicySnapshot, ModelSnapshot, ValueSnapshot) {
    let c = cfg();
    let learner = Learner::new(c.clone(), OBS, ACT, 0).unwrap();
    let batch = synthetic_batch(learner.policy(), 0, 400, 3).unwrap();
    let mut models = ModelTrainer::new(&c, OBS, ACT, DType::F32, 1).unwrap();
    let mut values = ValueTrainer::new(&c, OBS, DType::F32, 2).unwrap();
    let density = PolicyDensity::new(&learner.snapshot().unwrap()).unwrap();
    let w = windows_from_batch(&batch, c.model.window);
    let t = transitions_from_batch(&batch);
    for _ in 0..3 {
        models.train_step(&w).unwrap();
        values.train_step(&t, &density).unwrap();
    }
    (
        learner.snapshot().unwrap(),
        models.model().snapshot(3).unwrap(),
        values.value().snapshot(3).unwrap(),
    )
}

fn refused(r: Result<(), String>, what: &str, words: &str) {
    match r {
        Ok(()) => panic!("{what}: accepted"),
        Err(e) => assert!(e.contains(words), "{what}: {e:?} does not say {words:?}"),
    }
}

#[test]
fn snapshots_the_trainers_make_are_accepted() {
    let (p, m, v) = trained();
    p.validate().unwrap();
    m.validate().unwrap();
    v.validate().unwrap();
    let mut edge = p.clone();
    edge.log_std = vec![LOG_STD_MIN, LOG_STD_MAX];
    edge.validate().unwrap();
}

#[test]
fn poisoned_policies_are_refused_by_effect() {
    let (p, _, _) = trained();
    type Poison = fn(&mut PolicySnapshot);
    let cases: [(&str, Poison, &str); 8] = [
        ("log_std 1e30", |s| s.log_std[0] = 1e30, "log_std[0]"),
        ("log_std -1e30", |s| s.log_std[1] = -1e30, "log_std[1]"),
        ("log_std NaN", |s| s.log_std[0] = f32::NAN, "log_std"),
        ("log_std 3", |s| s.log_std[1] = 3.0, "outside"),
        (
            "NaN weight",
            |s| s.mu.weights[1][5] = f32::NAN,
            "weights[1][5]",
        ),
        (
            "inf bias",
            |s| s.mu.biases[2][0] = f32::INFINITY,
            "biases[2][0]",
        ),
        (
            "weights that overflow",
            |s| s.mu.weights.iter_mut().flatten().for_each(|w| *w = 1e38),
            "action",
        ),
        ("short log_std", |s| s.log_std.truncate(1), "log_std"),
    ];
    for (what, poison, words) in cases {
        let mut s = p.clone();
        poison(&mut s);
        refused(s.validate(), what, words);
    }
}

#[test]
fn poisoned_models_and_values_are_refused_by_effect() {
    let (_, m, v) = trained();
    type PoisonM = fn(&mut ModelSnapshot);
    let cases: [(&str, PoisonM, &str); 5] = [
        (
            "NaN weight",
            |s| s.delta.weights[0][3] = f32::NAN,
            "not finite",
        ),
        (
            "inf reward bias",
            |s| s.reward.biases[2][0] = f32::INFINITY,
            "reward",
        ),
        (
            "1e30 weights",
            |s| s.delta.weights.iter_mut().flatten().for_each(|w| *w = 1e30),
            "imagined state",
        ),
        (
            "1e30 reward weights",
            |s| {
                s.reward
                    .weights
                    .iter_mut()
                    .flatten()
                    .for_each(|w| *w = 1e30)
            },
            "imagined reward",
        ),
        (
            "wrong layer size",
            |s| s.delta.weights[1].pop().map_or((), drop),
            "layer",
        ),
    ];
    for (what, poison, words) in cases {
        let mut s = m.clone();
        poison(&mut s);
        refused(s.validate(), what, words);
    }
    type PoisonV = fn(&mut ValueSnapshot);
    let cases: [(&str, PoisonV, &str); 3] = [
        (
            "NaN weight",
            |s| s.net.weights[0][0] = f32::NAN,
            "not finite",
        ),
        ("NaN target", |s| s.target.biases[0][0] = f32::NAN, "target"),
        (
            "1e38 weights",
            |s| s.net.weights.iter_mut().flatten().for_each(|w| *w = 1e38),
            "value is",
        ),
    ];
    for (what, poison, words) in cases {
        let mut s = v.clone();
        poison(&mut s);
        refused(s.validate(), what, words);
    }
}

#[test]
fn finite_but_absurd_models_and_values_are_refused_against_the_data() {
    use mscv_algo::probe::judge_against_batch;
    use mscv_algo::{DynamicsModel, ValueFunction};
    let c = cfg();
    let (p, m, v) = trained();
    let policy = mscv_algo::GaussianPolicy::from_snapshot(&p, DType::F32).unwrap();
    let batch = synthetic_batch(&policy, 0, 300, 9).unwrap();
    let judge = |m: &ModelSnapshot, v: &ValueSnapshot| {
        judge_against_batch(
            &DynamicsModel::from_snapshot(m, DType::F32).unwrap(),
            &ValueFunction::from_snapshot(v, DType::F32).unwrap(),
            &batch,
            c.gamma,
        )
    };
    judge(&m, &v).unwrap();
    // the reward head's output bias at 1e38: finite, passes validation by effect, and imagines
    // rewards of ~1e38
    let mut absurd = m.clone();
    absurd.reward.biases.last_mut().unwrap()[0] = 1e38;
    refused(judge(&absurd, &v), "reward bias 1e38", "imagines reward");
    let mut absurd = m.clone();
    absurd.delta.biases.last_mut().unwrap()[1] = 1e12;
    refused(judge(&absurd, &v), "delta bias 1e12", "state component 1");
    let mut absurd = v.clone();
    absurd.net.biases.last_mut().unwrap()[0] = 1e15;
    refused(judge(&m, &absurd), "value bias 1e15", "value function says");
}
