//! The dense training kernels against candle: each loss's hand-written gradient equals
//! candle's autodiff and an f64 finite difference; training from the same start follows the
//! candle path's loss curve; checkpoints written before the kernels still load and train on.

// tests tweak a few fields of the default config, which reads better than struct updates
#![allow(clippy::field_reassign_with_default)]

use candle_core::{DType, Tensor, Var};
use mscv_algo::data::{synthetic_batch, transitions_from_batch, windows_from_batch};
use mscv_algo::dense::{MlpShape, RowNorm};
use mscv_algo::model::{ModelView, Unroll, WindowView};
use mscv_algo::nets::{DEVICE, MlpParams};
use mscv_algo::policy::{PolicyDensity, log_prob};
use mscv_algo::reference::{CandleModelTrainer, CandleValueTrainer};
use mscv_algo::{AlgoConfig, GaussianPolicy, Learner, ModelTrainer, ValueTrainer};
use mscv_types::{TransitionBatch, WindowBatch};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

const OBS: usize = 5;
const ACT: usize = 2;

fn cfg() -> AlgoConfig {
    let mut c = AlgoConfig::default();
    c.value.hidden = vec![16, 12];
    c.model.hidden = vec![24, 20];
    c
}

/// `max |a - b| / max |b|`: the error relative to the gradient's scale (entries near zero
/// have no relative error of their own to speak of).
fn rel_err(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    let scale = b.iter().fold(0.0f64, |m, x| m.max(x.abs()));
    let err = a
        .iter()
        .zip(b)
        .fold(0.0f64, |m, (x, y)| m.max((x - y).abs()));
    err / scale.max(1e-300)
}

fn widen(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&x| x as f64).collect()
}

/// Candle tensors (f64) for an MLP of `shape` with flat parameters `p`.
fn mlp_f64(shape: &MlpShape, p: &[f64]) -> MlpParams {
    MlpParams {
        activation: shape.activation(),
        layers: (0..shape.layers())
            .map(|l| {
                let (i, o) = (shape.sizes()[l], shape.sizes()[l + 1]);
                (
                    Tensor::from_slice(&p[shape.weight(l)], (i, o), &DEVICE).unwrap(),
                    Tensor::from_slice(&p[shape.bias(l)], o, &DEVICE).unwrap(),
                )
            })
            .collect(),
    }
}

/// A trained-looking setup: a policy that moved away from the behaviour policy, a value
/// function with non-trivial statistics, a batch with terminations and time-limit cuts.
struct Setup {
    learner: Learner,
    transitions: TransitionBatch,
    windows: WindowBatch,
    batch: mscv_types::Batch,
}

fn setup() -> Setup {
    let c = cfg();
    let learner = Learner::new(c.clone(), OBS, ACT, 3).unwrap();
    let batch = synthetic_batch(learner.policy(), 0, 600, 9).unwrap();
    let mut t = transitions_from_batch(&batch);
    // some transitions far more likely under the current policy than under the behaviour
    // one (truncated at w_max), others less likely
    for (i, lp) in t.logp.iter_mut().enumerate() {
        *lp += match i % 7 {
            0 => -4.0,
            3 => 0.7,
            _ => 0.0,
        };
    }
    let terminated = t.terminated.iter().filter(|&&x| x).count();
    assert!(terminated > 0 && terminated < t.count());
    // move the policy so that the weights are not all one
    let theta: Vec<f64> = learner
        .policy()
        .flat()
        .unwrap()
        .iter()
        .enumerate()
        .map(|(i, x)| x + 0.05 * ((i as f64) * 0.37).sin())
        .collect();
    learner.policy().set_flat(&theta).unwrap();
    let windows = windows_from_batch(&batch, c.model.window);
    Setup {
        learner,
        transitions: t,
        windows,
        batch,
    }
}

/// A value trainer with statistics and weights moved away from their initial values.
fn trained_value(s: &Setup, density: &PolicyDensity) -> ValueTrainer {
    let mut v = ValueTrainer::new(&cfg(), OBS, DType::F32, 11).unwrap();
    v.fit_on_policy(&s.batch).unwrap();
    for part in s.transitions.chunks(64).take(5) {
        v.train_step(&part, density).unwrap();
    }
    v
}

/// Algorithm 2's loss in f64 through candle, at flat net parameters `psi`.
fn candle_value_loss(
    v: &ValueTrainer,
    policy: &GaussianPolicy,
    t: &TransitionBatch,
    psi: &Tensor,
    shape: &MlpShape,
) -> Tensor {
    let c = cfg();
    let (b, n, m) = (t.count(), OBS, ACT);
    let f = |x: &[f32], cols| {
        Tensor::from_slice(x, (b, cols), &DEVICE)
            .unwrap()
            .to_dtype(DType::F64)
            .unwrap()
    };
    let (obs, next, actions) = (f(&t.obs, n), f(&t.next_obs, n), f(&t.actions, m));
    // importance weights with the policy in f64
    let p = GaussianPolicy::from_snapshot(&policy.snapshot(0).unwrap(), DType::F64).unwrap();
    let pd = p.detached().unwrap();
    let pn = p.obs_norm.frozen(DType::F64).unwrap();
    let logp: Vec<f64> = log_prob(
        &pd.mean(&pn.normalize(&obs).unwrap()).unwrap(),
        &pd.log_std,
        &actions,
    )
    .unwrap()
    .to_vec1()
    .unwrap();
    let mut w: Vec<f64> = logp
        .iter()
        .zip(&t.logp)
        .map(|(a, b)| (a - *b as f64).exp().min(c.value.w_max))
        .collect();
    assert!(
        w.contains(&c.value.w_max),
        "the batch should truncate some weights"
    );
    let sum: f64 = w.iter().sum();
    w.iter_mut().for_each(|x| *x /= sum);
    // targets from psi' (constants), in the net's units
    let value = v.value();
    let (scale, shift) = value.output_affine();
    let norm = value.obs_norm.frozen(DType::F64).unwrap();
    let target = mlp_f64(shape, &widen(value.target()));
    let v_next: Vec<f64> = target
        .forward(&norm.normalize(&next).unwrap())
        .unwrap()
        .squeeze(1)
        .unwrap()
        .affine(scale, shift)
        .unwrap()
        .to_vec1()
        .unwrap();
    let y: Vec<f64> = (0..b)
        .map(|i| {
            let cont = if t.terminated[i] { 0.0 } else { 1.0 };
            (t.rewards[i] as f64 + c.gamma * cont * v_next[i] - shift) / scale
        })
        .collect();
    // the net with parameters psi
    let mut layers = Vec::new();
    for l in 0..shape.layers() {
        let (i, o) = (shape.sizes()[l], shape.sizes()[l + 1]);
        let wr = shape.weight(l);
        let br = shape.bias(l);
        layers.push((
            psi.narrow(0, wr.start, wr.len())
                .unwrap()
                .reshape((i, o))
                .unwrap(),
            psi.narrow(0, br.start, br.len()).unwrap(),
        ));
    }
    let net = MlpParams {
        activation: shape.activation(),
        layers,
    };
    let out = net
        .forward(&norm.normalize(&obs).unwrap())
        .unwrap()
        .squeeze(1)
        .unwrap();
    let y = Tensor::from_vec(y, b, &DEVICE).unwrap();
    let w = Tensor::from_vec(w, b, &DEVICE).unwrap();
    out.sub(&y)
        .unwrap()
        .sqr()
        .unwrap()
        .mul(&w)
        .unwrap()
        .sum_all()
        .unwrap()
        .affine(0.5, 0.0)
        .unwrap()
}

#[test]
fn the_off_policy_value_gradient_equals_candle_autodiff_and_finite_differences() {
    let s = setup();
    let density = PolicyDensity::from_policy(s.learner.policy()).unwrap();
    let mut v = trained_value(&s, &density);
    let t = s.transitions.chunks(256).next().unwrap();
    let (loss, grad) = v.off_policy_gradient(&t, &density).unwrap();
    let shape = v.value().net().shape.clone();
    let psi0 = widen(&v.value().net().params);

    let psi = Var::from_slice(&psi0, psi0.len(), &DEVICE).unwrap();
    let l = candle_value_loss(&v, s.learner.policy(), &t, psi.as_tensor(), &shape);
    let autodiff: Vec<f64> = l
        .backward()
        .unwrap()
        .get(psi.as_tensor())
        .unwrap()
        .to_vec1()
        .unwrap();
    let l0: f64 = l.to_scalar().unwrap();
    assert!(
        ((loss - l0) / l0).abs() < 1e-5,
        "loss {loss} vs candle {l0}"
    );
    let e = rel_err(&widen(&grad), &autodiff);
    assert!(e < 1e-5, "hand-written vs autodiff: {e:e}");

    // central differences of the f64 loss, every parameter
    let h = 1e-6;
    let fd: Vec<f64> = (0..psi0.len())
        .map(|i| {
            let at = |d: f64| {
                let mut p = psi0.clone();
                p[i] += d;
                let p = Tensor::from_vec(p, psi0.len(), &DEVICE).unwrap();
                candle_value_loss(&v, s.learner.policy(), &t, &p, &shape)
                    .to_scalar::<f64>()
                    .unwrap()
            };
            (at(h) - at(-h)) / (2.0 * h)
        })
        .collect();
    let e = rel_err(&widen(&grad), &fd);
    assert!(e < 1e-5, "hand-written vs finite differences: {e:e}");
    assert!(rel_err(&autodiff, &fd) < 1e-7);
}

#[test]
fn off_policy_value_training_follows_the_candle_loss_curve() {
    let s = setup();
    let density = PolicyDensity::from_policy(s.learner.policy()).unwrap();
    let dense = trained_value(&s, &density);
    let mut candle = CandleValueTrainer::from_value(&cfg(), dense.value(), DType::F32).unwrap();
    // the same start: weights, statistics and a fresh optimizer on both sides
    let mut dense = ValueTrainer::from_value(&cfg(), dense.value().clone(), 0).unwrap();
    let mut worst = 0.0f64;
    for step in 0..60 {
        let t = s.transitions.chunks(100).nth(step % 6).unwrap();
        let a = dense.train_step(&t, &density).unwrap();
        let b = candle.train_step(&t, s.learner.policy()).unwrap();
        worst = worst.max(((a.loss - b.loss) / b.loss).abs());
        assert!((a.effective_sample_size - b.effective_sample_size).abs() < 1e-3);
        assert_eq!(a.truncated_fraction, b.truncated_fraction);
    }
    assert!(worst < 1e-3, "loss curves differ by {worst:e} (relative)");
    let obs = &s.transitions.obs[..40 * OBS];
    let (pa, pb) = (
        dense.value().predict(obs).unwrap(),
        candle.to_value().unwrap().predict(obs).unwrap(),
    );
    let e = rel_err(&widen(&pa), &widen(&pb));
    assert!(e < 1e-3, "predictions after 60 steps differ by {e:e}");
}

#[test]
fn the_on_policy_fit_follows_the_candle_path() {
    let s = setup();
    let c = cfg();
    let start = ValueTrainer::new(&c, OBS, DType::F32, 21).unwrap();
    let mut candle = CandleValueTrainer::from_value(&c, start.value(), DType::F32).unwrap();
    let mut dense = start;
    let a = dense.fit_on_policy(&s.batch).unwrap();
    let b = candle
        .fit_on_policy(&s.batch, c.gae_lambda, &mut ChaCha8Rng::seed_from_u64(21))
        .unwrap();
    assert_eq!(a.steps, c.value.onpolicy_epochs * 600usize.div_ceil(128));
    assert!(
        ((a.loss - b) / b).abs() < 1e-3,
        "mean loss {} vs {b}",
        a.loss
    );
    let obs = &s.batch.obs[..50 * OBS];
    let e = rel_err(
        &widen(&dense.value().predict(obs).unwrap()),
        &widen(&candle.to_value().unwrap().predict(obs).unwrap()),
    );
    assert!(e < 1e-3, "fitted values differ by {e:e}");
}

/// The model's loss in f64 through the same kernels, at flat parameters (d, r).
fn model_loss_f64(
    d_shape: &MlpShape,
    d: &[f64],
    r_shape: &MlpShape,
    r: &[f64],
    obs: &RowNorm<f64>,
    delta: &RowNorm<f64>,
    w: &WindowView<'_, f64>,
) -> f64 {
    let view = ModelView {
        d_shape,
        d,
        r_shape,
        r,
        obs,
        delta,
    };
    Unroll::new().loss(&view, w, cfg().model.alpha).0
}

#[test]
fn the_model_gradient_equals_candle_autodiff_and_finite_differences() {
    let s = setup();
    let c = cfg();
    for (normalize, clip) in [(true, 10.0), (true, 1.2), (false, 10.0)] {
        let mut c = c.clone();
        c.model.normalize = normalize;
        c.model.obs_clip = clip;
        let mut m = ModelTrainer::new(&c, OBS, ACT, DType::F32, 5).unwrap();
        // statistics and weights away from their initial values
        m.pretrain(&s.windows, 20, 64).unwrap();
        let mut w = s.windows.clone();
        let keep = 48;
        w.obs.truncate(keep * (w.k + 1) * OBS);
        w.actions.truncate(keep * w.k * ACT);
        w.rewards.truncate(keep * w.k);
        let (stats, grad) = m.gradient(&w).unwrap();

        let reference = CandleModelTrainer::from_model(&c, m.model(), DType::F64).unwrap();
        let (l, _, _) = reference.loss_graph(&w).unwrap();
        let l: f64 = l.to_scalar().unwrap();
        assert!(
            ((stats.loss - l) / l).abs() < 1e-5,
            "loss {} vs candle {l}",
            stats.loss
        );
        let autodiff = reference.gradient(&w).unwrap();
        let e = rel_err(&widen(&grad), &autodiff);
        assert!(
            e < 1e-5,
            "normalize {normalize} clip {clip}: vs autodiff {e:e}"
        );

        // the same kernels in f64 against central differences
        let model = m.model();
        let (ds, rs) = (&model.delta_net().shape, &model.reward_net().shape);
        let (d0, r0) = (
            widen(&model.delta_net().params),
            widen(&model.reward_net().params),
        );
        let (on, dn) = (
            RowNorm::<f64>::from_running(&model.obs_norm),
            RowNorm::<f64>::from_running(&model.delta_norm),
        );
        let (wo, wa, wr) = (widen(&w.obs), widen(&w.actions), widen(&w.rewards));
        let wv = WindowView {
            obs: &wo,
            actions: &wa,
            rewards: &wr,
            count: w.count(),
            k: w.k,
            n: OBS,
            m: ACT,
        };
        let view = ModelView {
            d_shape: ds,
            d: &d0,
            r_shape: rs,
            r: &r0,
            obs: &on,
            delta: &dn,
        };
        let mut unroll = Unroll::<f64>::new();
        unroll.loss(&view, &wv, c.model.alpha);
        let (mut gd, mut gr) = (vec![0.0; ds.len()], vec![0.0; rs.len()]);
        unroll.backward(&view, &wv, c.model.alpha, &mut gd, &mut gr);
        let exact = [gd, gr].concat();
        let e = rel_err(&exact, &autodiff);
        assert!(e < 1e-9, "f64 kernels vs autodiff: {e:e}");
        let h = 1e-6;
        // every 7th parameter: the unroll is the costly part of this test
        for i in (0..exact.len()).step_by(7) {
            let at = |delta_p: f64| {
                let (mut d, mut r) = (d0.clone(), r0.clone());
                if i < d.len() {
                    d[i] += delta_p;
                } else {
                    r[i - d0.len()] += delta_p;
                }
                model_loss_f64(ds, &d, rs, &r, &on, &dn, &wv)
            };
            let fd = (at(h) - at(-h)) / (2.0 * h);
            let scale = exact.iter().fold(0.0f64, |m, x| m.max(x.abs()));
            assert!(
                (fd - exact[i]).abs() < 1e-6 * scale,
                "param {i}: finite difference {fd} vs {}",
                exact[i]
            );
        }
    }
}

#[test]
fn model_training_follows_the_candle_loss_curve() {
    let s = setup();
    let c = cfg();
    let start = ModelTrainer::new(&c, OBS, ACT, DType::F32, 8).unwrap();
    let mut candle = CandleModelTrainer::from_model(&c, start.model(), DType::F32).unwrap();
    let mut dense = start;
    let mut worst = 0.0f64;
    for step in 0..40 {
        let mut w = s.windows.clone();
        let (a, b) = (step % 5 * 40, step % 5 * 40 + 64);
        let k = w.k;
        w.obs = w.obs[a * (k + 1) * OBS..b * (k + 1) * OBS].to_vec();
        w.actions = w.actions[a * k * ACT..b * k * ACT].to_vec();
        w.rewards = w.rewards[a * k..b * k].to_vec();
        let x = dense.train_step(&w).unwrap();
        let y = candle.train_step(&w).unwrap();
        worst = worst.max(((x.loss - y.loss) / y.loss).abs());
        assert!(((x.grad_norm - y.grad_norm) / y.grad_norm).abs() < 1e-3);
    }
    assert!(worst < 1e-3, "loss curves differ by {worst:e} (relative)");
    assert_eq!(dense.model().obs_norm, candle.obs_norm);
    assert_eq!(dense.model().delta_norm, candle.delta_norm);
}

mod checkpoints_from_the_candle_era {
    //! Written by the trainers as they were before the dense kernels (candle `Var`s, Adam
    //! state per `Var`): 5 steps of each, then their checkpoints, then 3 more steps whose
    //! losses `expected.json` holds.
    use super::*;

    const DIR: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures");

    fn fixture_cfg() -> AlgoConfig {
        let mut c = AlgoConfig::default();
        c.model.hidden = vec![16, 16];
        c.value.hidden = vec![16, 16];
        c
    }

    fn expected() -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(format!("{DIR}/expected.json")).unwrap())
            .unwrap()
    }

    fn f32s(v: &serde_json::Value) -> Vec<f32> {
        v.as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap() as f32)
            .collect()
    }

    #[test]
    fn load_and_continue_training_as_they_did() {
        let c = fixture_cfg();
        let e = expected();
        let policy = mscv_algo::PolicySnapshot::load(format!("{DIR}/policy.safetensors")).unwrap();
        let density = PolicyDensity::new(&policy).unwrap();
        let wj = &e["windows"];
        let w = WindowBatch {
            k: wj["k"].as_u64().unwrap() as usize,
            obs_dim: 4,
            act_dim: 2,
            obs: f32s(&wj["obs"]),
            actions: f32s(&wj["actions"]),
            rewards: f32s(&wj["rewards"]),
        };
        let tj = &e["transitions"];
        let t = TransitionBatch {
            obs_dim: 4,
            act_dim: 2,
            obs: f32s(&tj["obs"]),
            next_obs: f32s(&tj["next_obs"]),
            actions: f32s(&tj["actions"]),
            rewards: f32s(&tj["rewards"]),
            logp: f32s(&tj["logp"]),
            terminated: tj["terminated"]
                .as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_bool().unwrap())
                .collect(),
            policy_version: vec![0; f32s(&tj["rewards"]).len()],
        };
        let mut m =
            ModelTrainer::load(&c, format!("{DIR}/model-trainer.safetensors"), DType::F32).unwrap();
        assert_eq!(m.updates, 5);
        assert_eq!(m.adam().step, 5);
        for want in e["next_model_losses"].as_array().unwrap() {
            let want = want.as_f64().unwrap();
            let got = m.train_step(&w).unwrap().loss;
            assert!(
                ((got - want) / want).abs() < 1e-4,
                "model loss {got} vs {want}"
            );
        }
        let mut v =
            ValueTrainer::load(&c, format!("{DIR}/value-trainer.safetensors"), DType::F32).unwrap();
        assert_eq!(v.updates, 5);
        for want in e["next_value_losses"].as_array().unwrap() {
            let want = want.as_f64().unwrap();
            let got = v.train_step(&t, &density).unwrap().loss;
            assert!(
                ((got - want) / want).abs() < 1e-4,
                "value loss {got} vs {want}"
            );
        }
        let pred = v.value().predict(&t.obs[..8 * 4]).unwrap();
        let e = rel_err(&widen(&pred), &widen(&f32s(&e["value_predictions_after"])));
        assert!(e < 1e-4, "value predictions differ by {e:e}");
    }
}
