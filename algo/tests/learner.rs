//! The TRPO step's guarantees and the learner's refusals.

// tests tweak a few fields of the default config, which reads better than struct updates
#![allow(clippy::field_reassign_with_default)]

use candle_core::DType;
use mscv_algo::data::synthetic_batch;
use mscv_algo::{
    Algo, AlgoConfig, AlgoError, Learner, ModelTrainer, PolicyInference, PolicySnapshot,
    ValueTrainer,
};

const OBS: usize = 5;
const ACT: usize = 2;

/// Mean KL(old || new) over the batch's observations, from two snapshots' plain forwards.
fn kl(old: &PolicySnapshot, new: &PolicySnapshot, obs: &[f32]) -> f64 {
    let (mut po, mut pn) = (
        PolicyInference::new(old).unwrap(),
        PolicyInference::new(new).unwrap(),
    );
    let (mut mo, mut mn) = (vec![0f32; ACT], vec![0f32; ACT]);
    let rows = obs.len() / OBS;
    let mut total = 0.0;
    for s in obs.chunks_exact(OBS) {
        po.mean(s, &mut mo);
        pn.mean(s, &mut mn);
        for i in 0..ACT {
            let (lo, ln) = (old.log_std[i] as f64, new.log_std[i] as f64);
            total += ln - lo
                + ((2.0 * lo).exp() + (mo[i] - mn[i]).powi(2) as f64) / (2.0 * (2.0 * ln).exp())
                - 0.5;
        }
    }
    total / rows as f64
}

fn trainers(cfg: &AlgoConfig) -> (ModelTrainer, ValueTrainer) {
    (
        ModelTrainer::new(cfg, OBS, ACT, DType::F32, 1).unwrap(),
        ValueTrainer::new(cfg, OBS, DType::F32, 2).unwrap(),
    )
}

#[test]
fn a_trpo_step_never_exceeds_the_kl_bound() {
    for max_kl in [0.01, 1e-4] {
        for algo in [Algo::Mscv, Algo::Trpo] {
            let mut cfg = AlgoConfig::default();
            cfg.trpo.max_kl = max_kl;
            cfg.policy.output_gain = 1.0;
            let (models, mut values) = trainers(&cfg);
            let mut learner = Learner::new(cfg.clone(), OBS, ACT, 0).unwrap();
            let mut accepted = 0;
            let mut largest: f64 = 0.0;
            for it in 0..4 {
                let batch =
                    synthetic_batch(learner.policy(), learner.version(), 1500, 10 + it).unwrap();
                let old = learner.snapshot().unwrap();
                let stats = learner
                    .update(&batch, models.model(), values.value(), algo)
                    .unwrap();
                // the trust region is on theta at the iteration's frozen normalizer
                let mut new = learner.snapshot().unwrap();
                new.obs_norm = old.obs_norm.clone();
                let measured = kl(&old, &new, &batch.obs);
                assert!(
                    stats.kl <= max_kl,
                    "{algo:?}: reported KL {} > {max_kl}",
                    stats.kl
                );
                assert!(
                    measured <= max_kl * 1.001 + 1e-7,
                    "{algo:?}: measured KL {measured} > {max_kl}"
                );
                assert!(
                    (measured - stats.kl).abs() <= 1e-3 * max_kl + 1e-7,
                    "{measured} vs {}",
                    stats.kl
                );
                assert_eq!(stats.version, it + 1);
                accepted += stats.accepted as usize;
                largest = largest.max(measured);
                values.fit_on_policy(&batch).unwrap();
            }
            println!("{algo:?}, delta = {max_kl}: {accepted}/4 accepted, largest KL {largest:.3e}");
            assert!(
                accepted > 0 && largest > 0.1 * max_kl,
                "{algo:?}: no real step taken"
            );
        }
    }
}

#[test]
fn a_batch_of_another_version_is_refused() {
    let cfg = AlgoConfig::default();
    let (models, values) = trainers(&cfg);
    let mut learner = Learner::new(cfg, OBS, ACT, 0).unwrap();
    let batch = synthetic_batch(learner.policy(), 3, 200, 1).unwrap();
    match learner.update(&batch, models.model(), values.value(), Algo::Mscv) {
        Err(AlgoError::StaleBatch {
            got: 3,
            expected: 0,
        }) => {}
        other => panic!("{other:?}"),
    }
}

#[test]
fn an_update_that_would_write_nan_is_refused_and_changes_nothing() {
    let cfg = AlgoConfig::default();
    let (models, values) = trainers(&cfg);
    let mut learner = Learner::new(cfg.clone(), OBS, ACT, 0).unwrap();
    let batch = synthetic_batch(learner.policy(), 0, 300, 1).unwrap();
    let before = learner.snapshot().unwrap();

    // NaN in the data
    let mut bad = batch.clone();
    bad.rewards[17] = f32::NAN;
    let err = learner
        .update(&bad, models.model(), values.value(), Algo::Trpo)
        .unwrap_err();
    assert!(matches!(err, AlgoError::NonFinite { .. }), "{err}");

    // a value net that outputs NaN: the advantages are NaN
    let mut vs = values.value().snapshot(0).unwrap();
    vs.net.biases[1][0] = f32::NAN;
    let nan_value = mscv_algo::ValueFunction::from_snapshot(&vs, DType::F32).unwrap();
    let err = learner
        .update(&batch, models.model(), &nan_value, Algo::Trpo)
        .unwrap_err();
    assert!(matches!(err, AlgoError::NonFinite { .. }), "{err}");

    assert_eq!(learner.snapshot().unwrap(), before);
    assert_eq!(learner.version(), 0);
    // and the learner still works afterwards
    let stats = learner
        .update(&batch, models.model(), values.value(), Algo::Mscv)
        .unwrap();
    assert_eq!(learner.version(), 1);
    assert_eq!(stats.cv_fallback, None);
}

#[test]
fn a_model_that_imagines_nonsense_costs_one_iteration_its_control_variate_not_the_run() {
    let mut cfg = AlgoConfig::default();
    // the refined value is MSCV's alone; without it eta = 0 is exactly TRPO's step
    cfg.mscv.refine_value = false;
    let (models, values) = trainers(&cfg);
    let mut learner = Learner::new(cfg.clone(), OBS, ACT, 0).unwrap();
    let mut trpo = Learner::new(cfg.clone(), OBS, ACT, 0).unwrap();
    type Poison = fn(&mut mscv_algo::ModelSnapshot);
    let poison: [(&str, Poison); 3] = [
        ("NaN bias", |m| m.delta.biases[0][3] = f32::NAN),
        ("NaN reward weight", |m| m.reward.weights[1][7] = f32::NAN),
        ("infinite reward bias", |m| {
            m.reward.biases[2][0] = f32::INFINITY
        }),
    ];
    for (it, (what, poison)) in poison.into_iter().enumerate() {
        let batch = synthetic_batch(learner.policy(), learner.version(), 300, it as u64).unwrap();
        let mut ms = models.model().snapshot(0).unwrap();
        poison(&mut ms);
        let bad = mscv_algo::DynamicsModel::from_snapshot(&ms, DType::F32).unwrap();
        let stats = learner
            .update(&batch, &bad, values.value(), Algo::Mscv)
            .unwrap_or_else(|e| panic!("{what}: {e}"));
        assert!(stats.cv_fallback.is_some(), "{what}: no fallback");
        assert_eq!(stats.eta, 0.0, "{what}");
        assert!(stats.metrics().contains(&("mscv/cv_fallback".into(), 1.0)));
        // eta = 0 is TRPO's step: the same theta as a TRPO learner on the same batch
        trpo.update(&batch, models.model(), values.value(), Algo::Trpo)
            .unwrap();
        assert_eq!(
            learner.snapshot().unwrap(),
            trpo.snapshot().unwrap(),
            "{what}: the fallback is the plain TRPO step"
        );
    }
    // weights that overflow inside the model: the observation clip keeps what it imagines
    // finite, so this is a useless control variate, not a broken one; the update goes on
    let mut ms = models.model().snapshot(0).unwrap();
    ms.delta
        .weights
        .iter_mut()
        .flatten()
        .for_each(|w| *w = 1e30);
    let bad = mscv_algo::DynamicsModel::from_snapshot(&ms, DType::F32).unwrap();
    let batch = synthetic_batch(learner.policy(), learner.version(), 300, 9).unwrap();
    learner
        .update(&batch, &bad, values.value(), Algo::Mscv)
        .unwrap();
    assert!(learner.snapshot().unwrap().validate().is_ok());
    assert_eq!(learner.version(), 4);
}

#[test]
fn fresh_noise_draws_and_every_signal_run_end_to_end() {
    use mscv_algo::config::{RolloutNoise, Signal};
    for (signal, noise) in [
        (Signal::Gae, RolloutNoise::Fresh),
        (Signal::Kstep, RolloutNoise::Recorded),
        (Signal::Full, RolloutNoise::Recorded),
    ] {
        let mut cfg = AlgoConfig::default();
        cfg.mscv.signal = signal;
        cfg.mscv.noise = noise;
        cfg.mscv.draws = 3;
        cfg.mscv.k_max = 3;
        let (models, values) = trainers(&cfg);
        let mut learner = Learner::new(cfg, OBS, ACT, 0).unwrap();
        let batch = synthetic_batch(learner.policy(), 0, 400, 2).unwrap();
        let stats = learner
            .update(&batch, models.model(), values.value(), Algo::Mscv)
            .unwrap();
        assert_eq!(stats.cov.len(), 3);
        assert_eq!(stats.timings.embedding_steps.len(), 3);
        assert!(stats.var_ratio.is_finite() && stats.kl <= 0.01);
        assert!(stats.metrics().iter().any(|(k, _)| k == "mscv/corr_k3"));
    }
}

/// `gradient_splits` measures and changes nothing: the same batches give the same policy with
/// it on and off, for both algorithms and fresh rollout noise, and its numbers are sane.
#[test]
fn measuring_gradient_quality_changes_no_update() {
    for algo in [Algo::Mscv, Algo::Trpo] {
        let mut cfg = AlgoConfig::default();
        cfg.mscv.noise = mscv_algo::config::RolloutNoise::Fresh;
        let (models, values) = trainers(&cfg);
        let mut plain = Learner::new(cfg.clone(), OBS, ACT, 0).unwrap();
        cfg.gradient_splits = 4;
        let mut measured = Learner::new(cfg, OBS, ACT, 0).unwrap();
        for it in 0..2 {
            let batch = synthetic_batch(plain.policy(), plain.version(), 1200, 40 + it).unwrap();
            let a = plain
                .update(&batch, models.model(), values.value(), algo)
                .unwrap();
            let b = measured
                .update(&batch, models.model(), values.value(), algo)
                .unwrap();
            assert!(a.quality.is_none());
            let q = b.quality.expect("quality measured");
            assert!((2..=4).contains(&q.splits), "{algo:?}: {q:?}");
            for c in [q.cos_g_split, q.cos_x_split] {
                assert!((-1.0..=1.0).contains(&c), "{algo:?}: {q:?}");
            }
            assert!(q.nsr_g > 0.0 && q.nsr_x > 0.0, "{algo:?}: {q:?}");
            assert_eq!(
                plain.policy().flat().unwrap(),
                measured.policy().flat().unwrap(),
                "{algo:?}"
            );
        }
    }
}
