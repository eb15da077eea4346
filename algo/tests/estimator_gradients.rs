//! G1, G2 and the surrogate's gradient against finite differences of plain f64
//! re-implementations (tests/common), on tiny nets with every kind of trajectory end.

// tests tweak a few fields of the default config, which reads better than struct updates
#![allow(clippy::field_reassign_with_default)]
// matrix algebra written with indices, as in the formulas
#![allow(clippy::needless_range_loop)]

mod common;

use candle_core::DType;
use common::*;
use mscv_algo::config::{AlgoConfig, EpisodeEnd, EtaRule, HealthyBound, Signal};
use mscv_algo::model::DynamicsModel;
use mscv_algo::mscv::{self, ControlVariate};
use mscv_algo::nets::{Activation, Mlp};
use mscv_algo::normalizer::RunningNorm;
use mscv_algo::policy::GaussianPolicy;
use mscv_algo::value::ValueFunction;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

struct Setup {
    cfg: AlgoConfig,
    policy: GaussianPolicy,
    model: DynamicsModel,
    value: ValueFunction,
    batch: mscv_types::Batch,
}

fn setup(k: usize) -> Setup {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let mut cfg = AlgoConfig::default();
    cfg.gamma = 0.9;
    cfg.policy.hidden = vec![5];
    cfg.policy.output_gain = 1.0;
    cfg.policy.log_std_init = -0.4;
    cfg.mscv.k_max = k;
    cfg.mscv.fixed_k = Some(k);
    // the identities below are for eta = 1 at the fixed k
    cfg.mscv.eta_rule = EtaRule::Paper;
    cfg.mscv.signal = Signal::Full;
    cfg.mscv.center_advantages = false;
    let (n, m) = (3, 2);
    let mut policy = GaussianPolicy::new(&cfg.policy, n, m, DType::F64, &mut rng).unwrap();
    let stats: Vec<f32> = (0..n * 40)
        .map(|i| ((i * 37) % 23) as f32 * 0.1 - 1.0)
        .collect();
    policy.obs_norm.update(&stats).unwrap();
    let dm = Mlp::new(&[n + m, 6, n], Activation::Tanh, 0.5, DType::F64, &mut rng).unwrap();
    let rm = Mlp::new(
        &[2 * n + m, 6, 1],
        Activation::Tanh,
        1.0,
        DType::F64,
        &mut rng,
    )
    .unwrap();
    let mut on = RunningNorm::new(n, true, 10.0);
    on.update(&stats).unwrap();
    let mut dn = RunningNorm::new(n, true, f64::MAX);
    dn.update(&stats.iter().map(|x| 0.2 * x + 0.05).collect::<Vec<_>>())
        .unwrap();
    let model = DynamicsModel::from_parts(
        &dm.to_weights().unwrap(),
        &rm.to_weights().unwrap(),
        on,
        dn,
        DType::F64,
    )
    .unwrap();
    cfg.value.hidden = vec![4];
    let mut value = ValueFunction::new(&cfg.value, n, DType::F64, &mut rng).unwrap();
    value.obs_norm.update(&stats).unwrap();
    // a non-trivial output scale
    value.ret_norm.update(&[3.0, -1.0, 7.5]).unwrap();
    // a termination, a truncation, a cut, and a one-step trajectory
    let batch = mixed_batch(&policy, &[(4, true), (3, false), (1, true), (2, false)], 5);
    Setup {
        cfg,
        policy,
        model,
        value,
        batch,
    }
}

fn estimate(s: &Setup) -> mscv::GradientEstimate {
    estimate_with(s, ControlVariate::Model(&s.model), true)
        .unwrap()
        .0
}

/// The estimator on the setup's batch with the control variate `cv`, drawing from a fixed seed.
fn estimate_with(
    s: &Setup,
    cv: ControlVariate<'_>,
    split: bool,
) -> mscv_algo::Result<(mscv::GradientEstimate, mscv::Objective)> {
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    mscv::estimate(&s.cfg, &s.policy, &s.batch, cv, &s.value, &mut rng, split)
}

/// The estimator's A-bar at every step of the batch is `qbar(t)` - V(s_t), to 1e-6.
fn assert_a_bar(
    est: &mscv::GradientEstimate,
    s: &Setup,
    value: &PlainValue,
    what: &str,
    qbar: impl Fn(usize) -> f64,
) {
    for t in 0..s.batch.len() {
        let abar = qbar(t) - value.v(&row(&s.batch.obs, t, 3));
        assert!(
            (est.a_bar[t] - abar).abs() < 1e-6,
            "{what}, t = {t}: {} vs {abar}",
            est.a_bar[t]
        );
    }
}

/// Max relative error between `g` and the finite-difference gradient of the objective's
/// surrogate at the policy's current theta. It moves the policy itself, as the line search
/// does: the objective's theta_old (later steps, KL reference) must not move with it.
fn surrogate_gradient_error(s: &mut Setup, obj: &mscv::Objective, g: &[f64]) -> f64 {
    let theta = s.policy.flat().unwrap();
    let mut l = |th: &[f64]| {
        s.policy.set_flat(th).unwrap();
        obj.surrogate(&s.policy.detached().unwrap()).unwrap()
    };
    let fd = gradient_fd(&mut l, &theta, 1e-6);
    s.policy.set_flat(&theta).unwrap();
    max_rel_err(g, &fd)
}

#[test]
fn g2_matches_finite_differences_with_the_policy_perturbed_at_step_t_only() {
    for k in [1, 2, 3] {
        // qbar_reference is the realized reading, which stops at a real termination with no
        // noise to draw; the other readings have their own checks below
        let mut s = setup(k);
        s.cfg.mscv.episode_end = EpisodeEnd::Realized;
        let est = estimate(&s);
        let theta = s.policy.flat().unwrap();
        let old = PlainPolicy::new(&s.policy, &theta);
        let model = PlainModel::new(&s.model);
        let value = PlainValue::new(&s.value);
        let nb = s.batch.len();
        let gamma = s.cfg.gamma;
        // (1/N) sum_t Q-bar_t with theta at step t only, later steps at theta_old
        let mut at_t = |th: &[f64]| {
            let first = PlainPolicy::new(&s.policy, th);
            (0..nb)
                .map(|t| qbar_reference(&s.batch, t, k, gamma, &first, &old, &model, &value))
                .sum::<f64>()
                / nb as f64
        };
        let fd = gradient_fd(&mut at_t, &theta, 1e-6);
        let g2 = est.g2.clone().unwrap();
        let err = max_rel_err(&g2, &fd);
        println!("k = {k}: G2 vs finite differences at step t only: max rel err {err:.2e}");
        assert!(err < 1e-6, "k = {k}: G2 off by {err}");

        // the same quantity with theta live at every step (no stop-gradient) is different
        // whenever the rollout has a later policy evaluation, so the check above can fail
        let mut everywhere = |th: &[f64]| {
            let p = PlainPolicy::new(&s.policy, th);
            (0..nb)
                .map(|t| qbar_reference(&s.batch, t, k, gamma, &p, &p, &model, &value))
                .sum::<f64>()
                / nb as f64
        };
        let full = gradient_fd(&mut everywhere, &theta, 1e-6);
        let diff = max_rel_err(&g2, &full);
        println!("k = {k}: G2 vs the full-BPTT gradient: max rel diff {diff:.2e}");
        if k > 1 {
            assert!(
                diff > 1e-3,
                "k = {k}: stop-gradient indistinguishable ({diff})"
            );
        }

        // the embedding's values: A-bar = Q-bar - V(s_t), per step
        assert_a_bar(&est, &s, &value, &format!("k = {k}"), |t| {
            qbar_reference(&s.batch, t, k, gamma, &old, &old, &model, &value)
        });
    }
}

#[test]
fn g1_matches_finite_differences_of_the_log_density_weighted_by_the_corrected_signal() {
    let s = setup(2);
    let est = estimate(&s);
    let theta = s.policy.flat().unwrap();
    let (n, m) = (3, 2);
    let value = PlainValue::new(&s.value);
    let nb = s.batch.len();
    // A^ = Monte Carlo return - V (full signal), from the definition
    let left = s.batch.steps_left();
    let bi = s.batch.boundary_indices();
    let c: Vec<f64> = (0..nb)
        .map(|t| {
            let mut g = 0.0;
            for j in (0..left[t]).rev() {
                g = s.batch.rewards[t + j] as f64 + s.cfg.gamma * g;
                if j == left[t] - 1 {
                    let e = s.batch.ends[t + j];
                    let boot = if e.terminated {
                        0.0
                    } else {
                        value.v(&row(&s.batch.bootstrap_obs, bi[t], n))
                    };
                    g = s.batch.rewards[t + j] as f64 + s.cfg.gamma * boot;
                }
            }
            let a_hat = g - value.v(&row(&s.batch.obs, t, n));
            assert!(
                (a_hat - est.a_hat[t]).abs() < 1e-5,
                "A^ at {t}: {a_hat} vs {}",
                est.a_hat[t]
            );
            a_hat - est.a_bar[t]
        })
        .collect();
    let mut f = |th: &[f64]| {
        let p = PlainPolicy::new(&s.policy, th);
        (0..nb)
            .map(|t| p.log_prob(&row(&s.batch.obs, t, n), &row(&s.batch.actions, t, m)) * c[t])
            .sum::<f64>()
            / nb as f64
    };
    let fd = gradient_fd(&mut f, &theta, 1e-6);
    let err = max_rel_err(est.g1.as_ref().unwrap(), &fd);
    println!("G1 vs finite differences: max rel err {err:.2e}");
    assert!(err < 1e-5, "G1 off by {err}");
}

/// A healthy region on two of the toy's coordinates, tight enough that c(s') varies over the
/// imagined states (the toy's states are in [-1, 1] and drift by ~0.4 per step).
fn bounds() -> Vec<HealthyBound> {
    vec![
        HealthyBound {
            index: 0,
            lo: Some(-0.3),
            hi: Some(1.2),
            width: 0.4,
        },
        HealthyBound {
            index: 2,
            lo: None,
            hi: Some(0.5),
            width: 0.3,
        },
    ]
}

#[test]
fn g2_matches_finite_differences_for_every_episode_end() {
    // one imagined step: every variant is a plain function of theta at step t (no later
    // noise), so its gradient can be checked against the definition, terminal rows included
    for end in [
        EpisodeEnd::Realized,
        EpisodeEnd::Imagine,
        EpisodeEnd::Continuation,
    ] {
        let mut s = setup(1);
        s.cfg.mscv.episode_end = end;
        s.cfg.mscv.continuation.bounds = bounds();
        let est = estimate(&s);
        let theta = s.policy.flat().unwrap();
        let model = PlainModel::new(&s.model);
        let value = PlainValue::new(&s.value);
        let (nb, gamma, b) = (s.batch.len(), s.cfg.gamma, bounds());
        let mut at_t = |th: &[f64]| {
            let first = PlainPolicy::new(&s.policy, th);
            (0..nb)
                .map(|t| qbar1_reference(&s.batch, t, gamma, end, &b, &first, &model, &value))
                .sum::<f64>()
                / nb as f64
        };
        let fd = gradient_fd(&mut at_t, &theta, 1e-6);
        let err = max_rel_err(est.g2.as_ref().unwrap(), &fd);
        println!("{end:?}: G2 vs finite differences: max rel err {err:.2e}");
        assert!(err < 1e-6, "{end:?}: G2 off by {err}");
        let old = PlainPolicy::new(&s.policy, &theta);
        assert_a_bar(&est, &s, &value, &format!("{end:?}"), |t| {
            qbar1_reference(&s.batch, t, gamma, end, &b, &old, &model, &value)
        });
    }
}

#[test]
fn the_surrogate_gradient_at_theta_old_is_g_for_every_episode_end() {
    // k = 3 rolls on past the toy's terminations (fresh noise there): the hand-written
    // adjoint, the continuation's d log c / d s' included, must match the objective's
    // forward pass that the line search evaluates
    for end in [EpisodeEnd::Imagine, EpisodeEnd::Continuation] {
        let mut s = setup(3);
        s.cfg.mscv.episode_end = end;
        s.cfg.mscv.continuation.bounds = bounds();
        let (est, obj) = estimate_with(&s, ControlVariate::Model(&s.model), true).unwrap();
        let err = surrogate_gradient_error(&mut s, &obj, &est.g);
        println!("{end:?}, k = 3: grad L(theta_old) vs g: max rel err {err:.2e}");
        assert!(err < 1e-5, "{end:?}: grad L differs from g by {err}");
        // the continuation changes G2 (the check above can see it)
        if end == EpisodeEnd::Continuation {
            let mut plain = setup(3);
            plain.cfg.mscv.episode_end = EpisodeEnd::Imagine;
            let g2 = estimate(&plain).g2.unwrap();
            assert!(max_rel_err(est.g2.as_ref().unwrap(), &g2) > 1e-2);
        }
    }
}

#[test]
fn the_surrogate_gradient_at_theta_old_is_g() {
    for (k, eta_on) in [(2, true), (1, true), (2, false)] {
        let mut s = setup(k);
        if !eta_on {
            s.cfg.mscv.fixed_k = None;
        }
        let cv = if eta_on {
            ControlVariate::Model(&s.model)
        } else {
            ControlVariate::None
        };
        let (est, obj) = estimate_with(&s, cv, false).unwrap();
        let err = surrogate_gradient_error(&mut s, &obj, &est.g);
        println!(
            "k = {k}, eta = {}: grad L(theta_old) vs g: max rel err {err:.2e}",
            est.selection.eta
        );
        assert!(err < 1e-5, "grad L differs from g by {err}");
        let p = s.policy.detached().unwrap();
        assert!((obj.surrogate(&p).unwrap() - est.surrogate_old).abs() < 1e-9);
        assert!(obj.kl(&p).unwrap().abs() < 1e-12);
    }
}

#[test]
fn without_the_control_variate_the_estimate_is_trpos_with_the_same_value_function() {
    let mut s = setup(2);
    s.cfg.mscv.fixed_k = None;
    s.cfg.mscv.control_variate = false;
    let (plain, _) = estimate_with(&s, ControlVariate::None, false).unwrap();
    let ablated = estimate(&s);
    assert_eq!(ablated.selection.eta, 0.0);
    // the covariance test still ran, for the logs
    assert_eq!(ablated.selection.cov.len(), 2);
    assert_eq!(ablated.g, plain.g);
    assert_eq!(ablated.surrogate_old, plain.surrogate_old);
    assert!(ablated.value_explained_variance.is_finite());
}

/// The learned model's own f64 re-implementation, stepped as a simulator would be: the exact
/// path (host steps, forward-difference Jacobians) must give what the learned path gives.
#[derive(Debug)]
struct Simulated(PlainModel);

impl mscv_algo::exact::ExactModel for Simulated {
    fn obs_dim(&self) -> usize {
        3
    }
    fn act_dim(&self) -> usize {
        2
    }
    fn step(&self, s: &[f64], a: &[f64]) -> mscv_algo::Result<(Vec<f64>, Vec<f64>)> {
        let (mut next, mut r) = (Vec::new(), Vec::new());
        for (s, a) in s.chunks(3).zip(a.chunks(2)) {
            let (s2, rr) = self.0.step(s, a);
            next.extend(s2);
            r.push(rr);
        }
        Ok((next, r))
    }
}

#[test]
fn the_exact_model_path_gives_the_learned_paths_gradient_when_the_simulator_is_the_model() {
    for end in [
        EpisodeEnd::Realized,
        EpisodeEnd::Imagine,
        EpisodeEnd::Continuation,
    ] {
        let mut s = setup(3);
        s.cfg.mscv.episode_end = end;
        s.cfg.mscv.continuation.bounds = bounds();
        let learned = estimate(&s);
        let sim: mscv_algo::exact::SharedExactModel =
            std::sync::Arc::new(Simulated(PlainModel::new(&s.model)));
        let (est, obj) = estimate_with(&s, ControlVariate::Exact(&s.model, &sim), true).unwrap();
        let a_err = est
            .a_bar
            .iter()
            .zip(&learned.a_bar)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(a_err < 1e-9, "{end:?}: A-bar differs by {a_err}");
        // G2 through forward-difference Jacobians against the hand-written adjoint
        let g2_err = max_rel_err(est.g2.as_ref().unwrap(), learned.g2.as_ref().unwrap());
        println!("{end:?}: exact-path G2 vs learned-path G2: max rel err {g2_err:.2e}");
        assert!(g2_err < 1e-4, "{end:?}: G2 differs by {g2_err}");
        // and the objective the line search evaluates agrees with g on the exact path too
        let err = surrogate_gradient_error(&mut s, &obj, &est.g);
        assert!(err < 1e-4, "{end:?}: grad L differs from g by {err}");
    }
}

#[test]
fn an_exact_model_of_the_wrong_size_is_refused() {
    #[derive(Debug)]
    struct Wrong;
    impl mscv_algo::exact::ExactModel for Wrong {
        fn obs_dim(&self) -> usize {
            4
        }
        fn act_dim(&self) -> usize {
            2
        }
        fn step(&self, _: &[f64], _: &[f64]) -> mscv_algo::Result<(Vec<f64>, Vec<f64>)> {
            unreachable!("refused before any step")
        }
    }
    let s = setup(2);
    let wrong: mscv_algo::exact::SharedExactModel = std::sync::Arc::new(Wrong);
    let e = estimate_with(&s, ControlVariate::Exact(&s.model, &wrong), false)
        .unwrap_err()
        .to_string();
    assert!(e.contains("exact model"), "{e}");
}
