//! Snapshots and checkpoints: round trips restore identical outputs; corrupt or mismatched
//! bytes are clear errors.

// tests tweak a few fields of the default config, which reads better than struct updates
#![allow(clippy::field_reassign_with_default)]

use candle_core::{DType, Tensor};
use mscv_algo::config::RolloutNoise;
use mscv_algo::data::{synthetic_batch, transitions_from_batch, windows_from_batch};
use mscv_algo::nets::DEVICE;
use mscv_algo::policy::PolicyDensity;
use mscv_algo::{
    Algo, AlgoConfig, AlgoError, GaussianPolicy, Learner, ModelSnapshot, ModelTrainer,
    PolicyInference, PolicySnapshot, ValueSnapshot, ValueTrainer,
};

const OBS: usize = 6;
const ACT: usize = 2;

/// A scratch folder of the test's own (removed when the guard drops, failed or not) and the
/// path `name` in it.
fn tmp(name: &str) -> (tempfile::TempDir, std::path::PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join(name);
    (dir, path)
}

fn cfg() -> AlgoConfig {
    let mut c = AlgoConfig::default();
    c.mscv.noise = RolloutNoise::Fresh;
    c.mscv.draws = 2;
    c.model.hidden = vec![32, 32];
    c
}

/// A learner after one MSCV update on a synthetic batch, the model and value trainers it used,
/// and that batch.
fn updated_once(c: &AlgoConfig) -> (Learner, ModelTrainer, ValueTrainer, mscv_types::Batch) {
    let (models, values) = (
        ModelTrainer::new(c, OBS, ACT, DType::F32, 1).unwrap(),
        ValueTrainer::new(c, OBS, DType::F32, 2).unwrap(),
    );
    let mut learner = Learner::new(c.clone(), OBS, ACT, 0).unwrap();
    let batch = synthetic_batch(learner.policy(), 0, 300, 1).unwrap();
    learner
        .update(&batch, models.model(), values.value(), Algo::Mscv)
        .unwrap();
    (learner, models, values, batch)
}

#[test]
fn a_policy_snapshot_round_trip_restores_identical_outputs() {
    let c = cfg();
    let (learner, _, _, batch) = updated_once(&c);
    let snap = learner.snapshot().unwrap();
    assert_eq!(snap.version, 1);
    let bytes = snap.to_bytes();
    let back = PolicySnapshot::from_bytes(&bytes).unwrap();
    assert_eq!(back, snap);
    let (_dir, path) = tmp("policy.safetensors");
    snap.save(&path).unwrap();
    assert_eq!(PolicySnapshot::load(&path).unwrap(), snap);
    std::fs::remove_file(&path).unwrap();

    // the same actions from the original and the restored copy, plain and candle paths
    let (mut a, mut b) = (
        PolicyInference::new(&snap).unwrap(),
        PolicyInference::new(&back).unwrap(),
    );
    let (mut ya, mut yb) = ([0f32; ACT], [0f32; ACT]);
    for s in batch.obs.chunks_exact(OBS).take(50) {
        a.mean(s, &mut ya);
        b.mean(s, &mut yb);
        assert_eq!(ya, yb);
    }
    let p = GaussianPolicy::from_snapshot(&back, DType::F32).unwrap();
    let x = Tensor::from_slice(&batch.obs, (batch.len(), OBS), &DEVICE).unwrap();
    let mean = |p: &GaussianPolicy| -> Vec<Vec<f32>> {
        let xn = p
            .obs_norm
            .frozen(DType::F32)
            .unwrap()
            .normalize(&x)
            .unwrap();
        p.params().mean(&xn).unwrap().to_vec2().unwrap()
    };
    assert_eq!(mean(&p), mean(learner.policy()));
}

#[test]
fn a_learner_checkpoint_resumes_to_the_same_next_update() {
    let c = cfg();
    let (mut a, models, values, _) = updated_once(&c);
    let (_dir, path) = tmp("learner.safetensors");
    a.save(&path).unwrap();
    let mut b = Learner::load(c.clone(), &path, DType::F32).unwrap();
    std::fs::remove_file(&path).unwrap();
    assert_eq!(b.version(), 1);
    let next = synthetic_batch(a.policy(), 1, 300, 2).unwrap();
    // fresh rollout noise: identical only if the RNG was restored too
    let sa = a
        .update(&next, models.model(), values.value(), Algo::Mscv)
        .unwrap();
    let sb = b
        .update(&next, models.model(), values.value(), Algo::Mscv)
        .unwrap();
    assert_eq!(a.snapshot().unwrap(), b.snapshot().unwrap());
    assert_eq!(sa.kl, sb.kl);
}

#[test]
fn trainer_checkpoints_restore_weights_statistics_and_optimizer_state() {
    let c = cfg();
    let policy = Learner::new(c.clone(), OBS, ACT, 0).unwrap();
    let batch = synthetic_batch(policy.policy(), 0, 400, 3).unwrap();
    let windows = windows_from_batch(&batch, 4);
    let transitions = transitions_from_batch(&batch);

    let mut m = ModelTrainer::new(&c, OBS, ACT, DType::F32, 5).unwrap();
    m.pretrain(&windows, 5, 32).unwrap();
    let mut m2 =
        ModelTrainer::from_checkpoint(&c, &m.checkpoint_bytes().unwrap(), DType::F32).unwrap();
    m.pretrain(&windows, 3, 32).unwrap();
    m2.pretrain(&windows, 3, 32).unwrap();
    assert_eq!(
        m.model().snapshot(0).unwrap(),
        m2.model().snapshot(0).unwrap()
    );
    assert_eq!(m.adam(), m2.adam());
    assert_eq!(m.updates, m2.updates);

    let mut v = ValueTrainer::new(&c, OBS, DType::F32, 6).unwrap();
    v.train_step(
        &transitions,
        &PolicyDensity::from_policy(policy.policy()).unwrap(),
    )
    .unwrap();
    v.fit_on_policy(&batch).unwrap();
    let (_dir, path) = tmp("value.safetensors");
    v.save(&path).unwrap();
    let mut v2 = ValueTrainer::load(&c, &path, DType::F32).unwrap();
    std::fs::remove_file(&path).unwrap();
    v.train_step(
        &transitions,
        &PolicyDensity::from_policy(policy.policy()).unwrap(),
    )
    .unwrap();
    v2.train_step(
        &transitions,
        &PolicyDensity::from_policy(policy.policy()).unwrap(),
    )
    .unwrap();
    v.fit_on_policy(&batch).unwrap();
    v2.fit_on_policy(&batch).unwrap();
    assert_eq!(
        v.value().snapshot(0).unwrap(),
        v2.value().snapshot(0).unwrap()
    );

    // the shipped snapshots round trip too
    let vs = v.value().snapshot(7).unwrap();
    assert_eq!(ValueSnapshot::from_bytes(&vs.to_bytes()).unwrap(), vs);
    let ms = m.model().snapshot(9).unwrap();
    assert_eq!(ModelSnapshot::from_bytes(&ms.to_bytes()).unwrap(), ms);
}

#[test]
fn corrupt_or_mismatched_bytes_are_clear_errors() {
    let c = cfg();
    let learner = Learner::new(c.clone(), OBS, ACT, 0).unwrap();
    let bytes = learner.snapshot().unwrap().to_bytes();
    let corrupt =
        |r: Result<PolicySnapshot, AlgoError>| matches!(r, Err(AlgoError::CorruptSnapshot(_)));
    // truncated
    assert!(corrupt(PolicySnapshot::from_bytes(
        &bytes[..bytes.len() - 9]
    )));
    assert!(corrupt(PolicySnapshot::from_bytes(&bytes[..5])));
    // one flipped bit in the weights
    let mut flipped = bytes.clone();
    let at = bytes.len() - 100;
    flipped[at] ^= 0x10;
    assert!(corrupt(PolicySnapshot::from_bytes(&flipped)));
    // not safetensors at all
    assert!(corrupt(PolicySnapshot::from_bytes(
        b"definitely not a policy"
    )));
    // a model's bytes where a policy is expected
    let model = ModelTrainer::new(&c, OBS, ACT, DType::F32, 1).unwrap();
    let mb = model.model().snapshot(0).unwrap().to_bytes();
    match PolicySnapshot::from_bytes(&mb) {
        Err(AlgoError::SnapshotMismatch(msg)) => assert!(msg.contains("policy"), "{msg}"),
        other => panic!("{other:?}"),
    }
    // a checkpoint whose networks do not match the configuration
    let mut other = c.clone();
    other.policy.hidden = vec![32];
    assert!(matches!(
        Learner::from_checkpoint(other, &learner.checkpoint_bytes().unwrap(), DType::F32),
        Err(AlgoError::SnapshotMismatch(_))
    ));
    let mut other = c.clone();
    other.model.hidden = vec![200, 200];
    assert!(matches!(
        ModelTrainer::from_checkpoint(&other, &model.checkpoint_bytes().unwrap(), DType::F32),
        Err(AlgoError::SnapshotMismatch(_))
    ));
    // a missing file is an io error
    assert!(matches!(
        PolicySnapshot::load(tmp("does-not-exist").1),
        Err(AlgoError::Io(_))
    ));
}
