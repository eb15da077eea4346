//! The estimator on a linear-quadratic problem whose policy gradient is known exactly.
//!
//! Linear dynamics s' = A s + B a + w, quadratic reward r = -(s'Ps + a'Ra), a linear-Gaussian
//! policy a = K s + b + sigma eps (hidden = []), episodes of H steps from s_0 ~ N(m0, S0),
//! gamma = 1 and the `full` signal. The expected return J(theta) = sum_t E[r_t] is computed
//! exactly by propagating the state's mean and covariance; its gradient by central
//! differences of that exact expectation. Since the estimator averages over the N = E * H steps
//! of a batch, E[g] = grad J / H. The same problem checks that the learner actually learns.

// tests tweak a few fields of the default config, which reads better than struct updates
#![allow(clippy::field_reassign_with_default)]
// matrix algebra written with indices, as in the formulas
#![allow(clippy::needless_range_loop)]

mod common;

use candle_core::DType;
use mscv_algo::config::{
    AlgoConfig, CvForm, EpisodeEnd, EtaRule, HealthyBound, RolloutNoise, Signal,
};
use mscv_algo::model::DynamicsModel;
use mscv_algo::mscv::{self, ControlVariate};
use mscv_algo::nets::{Activation, MlpWeights};
use mscv_algo::normalizer::RunningNorm;
use mscv_algo::policy::GaussianPolicy;
use mscv_algo::value::ValueFunction;
use mscv_types::{Batch, StepEnd};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

const N: usize = 2;
const M: usize = 2;
const H: usize = 5;

/// Constants rounded through f32, so that networks holding them (f32 snapshots) are exact.
fn r(x: f64) -> f64 {
    x as f32 as f64
}

#[derive(Clone)]
struct Lq {
    a: [[f64; N]; N],
    b: [[f64; M]; N],
    p: [f64; N],
    q: [f64; M],
    m0: [f64; N],
    s0_std: f64,
    w_std: f64,
}

fn problem(w_std: f64) -> Lq {
    Lq {
        a: [[r(0.9), r(0.2)], [r(-0.1), r(0.8)]],
        b: [[r(0.5), 0.0], [r(0.1), r(0.4)]],
        p: [r(1.0), r(0.5)],
        q: [r(0.1), r(0.2)],
        m0: [1.0, -0.5],
        s0_std: 0.3,
        w_std,
    }
}

/// theta = [W (in x out, row-major), b, log_std]; a = W^T s + b + sigma eps.
fn theta0() -> Vec<f64> {
    // K = [[-0.4, 0.1], [0.05, -0.3]] as W = K^T
    vec![-0.4, 0.05, 0.1, -0.3, 0.1, -0.05, -0.6, -0.9]
}

fn policy_parts(theta: &[f64]) -> ([[f64; N]; M], [f64; M], [f64; M]) {
    let mut k = [[0.0; N]; M];
    for i in 0..N {
        for j in 0..M {
            k[j][i] = theta[i * M + j];
        }
    }
    let b = [theta[4], theta[5]];
    let sd = [theta[6].exp(), theta[7].exp()];
    (k, b, sd)
}

/// J(theta) = sum_{t<H} E[r_t], exactly.
fn exact_return(lq: &Lq, theta: &[f64]) -> f64 {
    let (k, b, sd) = policy_parts(theta);
    let mut m = lq.m0;
    let mut s = [[0.0; N]; N];
    for (i, row) in s.iter_mut().enumerate() {
        row[i] = lq.s0_std * lq.s0_std;
    }
    let mut total = 0.0;
    for _ in 0..H {
        // a = K s + b + sd eps: mean, covariance
        let mut ma = [0.0; M];
        let mut sa = [[0.0; M]; M];
        for j in 0..M {
            ma[j] = b[j] + (0..N).map(|i| k[j][i] * m[i]).sum::<f64>();
            for l in 0..M {
                sa[j][l] = (0..N)
                    .map(|i| (0..N).map(|i2| k[j][i] * s[i][i2] * k[l][i2]).sum::<f64>())
                    .sum();
            }
            sa[j][j] += sd[j] * sd[j];
        }
        let es: f64 = (0..N).map(|i| lq.p[i] * (s[i][i] + m[i] * m[i])).sum();
        let ea: f64 = (0..M).map(|j| lq.q[j] * (sa[j][j] + ma[j] * ma[j])).sum();
        total -= es + ea;
        // s' = (A + B K) s + B b + B sd eps + w
        let mut f = [[0.0; N]; N];
        for i in 0..N {
            for i2 in 0..N {
                f[i][i2] = lq.a[i][i2] + (0..M).map(|j| lq.b[i][j] * k[j][i2]).sum::<f64>();
            }
        }
        let mut m2 = [0.0; N];
        let mut s2 = [[0.0; N]; N];
        for i in 0..N {
            m2[i] = (0..N).map(|i2| f[i][i2] * m[i2]).sum::<f64>()
                + (0..M).map(|j| lq.b[i][j] * b[j]).sum::<f64>();
            for l in 0..N {
                let fsf: f64 = (0..N)
                    .map(|x| (0..N).map(|y| f[i][x] * s[x][y] * f[l][y]).sum::<f64>())
                    .sum();
                let bsb: f64 = (0..M)
                    .map(|j| lq.b[i][j] * sd[j] * sd[j] * lq.b[l][j])
                    .sum();
                s2[i][l] = fsf + bsb + if i == l { lq.w_std * lq.w_std } else { 0.0 };
            }
        }
        m = m2;
        s = s2;
    }
    total
}

/// E[g] for this batch layout: grad J / H, by central differences of the exact J.
fn true_gradient(lq: &Lq) -> Vec<f64> {
    let th = theta0();
    common::gradient_fd(&mut |t| exact_return(lq, t), &th, 1e-5)
        .iter()
        .map(|g| g / H as f64)
        .collect()
}

/// The estimator at one policy and value function, for the gradients of many batches (its
/// objective is not needed here).
struct Estimator<'a> {
    cfg: &'a AlgoConfig,
    policy: &'a GaussianPolicy,
    value: &'a ValueFunction,
}

impl<'a> Estimator<'a> {
    fn new(cfg: &'a AlgoConfig, policy: &'a GaussianPolicy, value: &'a ValueFunction) -> Self {
        Estimator { cfg, policy, value }
    }

    fn gradient(
        &self,
        batch: &Batch,
        cv: ControlVariate<'_>,
        rng: &mut ChaCha8Rng,
        split: bool,
    ) -> mscv::GradientEstimate {
        mscv::estimate(self.cfg, self.policy, batch, cv, self.value, rng, split)
            .unwrap()
            .0
    }
}

/// A start state drawn from the problem's initial distribution.
fn initial_state(lq: &Lq, rng: &mut ChaCha8Rng) -> [f64; N] {
    std::array::from_fn(|i| lq.m0[i] + lq.s0_std * rng.sample::<f64, _>(StandardNormal))
}

/// One step from `s` under the policy `th` (whose [`policy_parts`] are `parts`): pushes its
/// observation, noise, action, log-probability and reward (`alive` minus the quadratic cost)
/// onto `batch`, and returns the next state. The action's noise is drawn before the dynamics'.
fn step(
    lq: &Lq,
    th: &[f64],
    parts: &([[f64; N]; M], [f64; M], [f64; M]),
    s: &[f64; N],
    alive: f64,
    batch: &mut Batch,
    rng: &mut ChaCha8Rng,
) -> [f64; N] {
    let (k, b, sd) = parts;
    let eps: [f64; M] = std::array::from_fn(|_| rng.sample(StandardNormal));
    let a: [f64; M] = std::array::from_fn(|j| {
        b[j] + (0..N).map(|i| k[j][i] * s[i]).sum::<f64>() + sd[j] * eps[j]
    });
    let rew = alive
        - (0..N).map(|i| lq.p[i] * s[i] * s[i]).sum::<f64>()
        - (0..M).map(|j| lq.q[j] * a[j] * a[j]).sum::<f64>();
    let logp: f64 = (0..M)
        .map(|j| -0.5 * eps[j] * eps[j] - th[6 + j] - 0.5 * (2.0 * std::f64::consts::PI).ln())
        .sum();
    batch.obs.extend(s.iter().map(|&x| x as f32));
    batch.noise.extend(eps.iter().map(|&x| x as f32));
    batch.actions.extend(a.iter().map(|&x| x as f32));
    batch.logp.push(logp as f32);
    batch.rewards.push(rew as f32);
    std::array::from_fn(|i| {
        (0..N).map(|i2| lq.a[i][i2] * s[i2]).sum::<f64>()
            + (0..M).map(|j| lq.b[i][j] * a[j]).sum::<f64>()
            + lq.w_std * rng.sample::<f64, _>(StandardNormal)
    })
}

/// `episodes` episodes of H steps, all terminated at H.
fn simulate(lq: &Lq, episodes: usize, rng: &mut ChaCha8Rng) -> Batch {
    simulate_with(lq, &theta0(), episodes, rng)
}

fn simulate_with(lq: &Lq, th: &[f64], episodes: usize, rng: &mut ChaCha8Rng) -> Batch {
    let parts = policy_parts(th);
    let mut batch = Batch::new(0, N, M);
    for _ in 0..episodes {
        let mut s = initial_state(lq, rng);
        for t in 0..H {
            s = step(lq, th, &parts, &s, 0.0, &mut batch, rng);
            let last = t + 1 == H;
            batch.ends.push(StepEnd {
                boundary: last,
                terminated: last,
            });
            if last {
                batch.bootstrap_obs.extend(s.iter().map(|&x| x as f32));
            }
        }
    }
    batch
}

/// How the toy's episodes end.
#[derive(Clone, Copy, Debug)]
enum Ending {
    /// Terminated when |s_0| leaves `bound` after a step (a state-dependent condition, like
    /// a hopper's height), truncated by the time limit at `max_len` otherwise.
    Fall { bound: f64, max_len: usize },
    /// Truncated (not terminated) at a length drawn uniformly from `1..=max_len` before
    /// the episode starts: a time limit of varying length, independent of the actions.
    Truncate { max_len: usize },
}

/// Episodes under `ending` until the batch holds exactly `steps` steps (the last one cut
/// there, as the real batches are), with a reward of `alive` per step on top of the quadratic
/// cost (what an episode's end takes away, as a hopper's healthy reward). A fixed number of
/// steps matters: the estimator averages over the batch's N steps, and an N that falls with
/// the episodes' falls would correlate 1/N with every row's actions.
fn simulate_ending(
    lq: &Lq,
    steps: usize,
    ending: Ending,
    alive: f64,
    rng: &mut ChaCha8Rng,
) -> (Batch, usize) {
    let th = theta0();
    let parts = policy_parts(&th);
    let mut batch = Batch::new(0, N, M);
    let mut falls = 0;
    while batch.len() < steps {
        let max_len = match ending {
            Ending::Fall { max_len, .. } => max_len,
            Ending::Truncate { max_len } => rng.random_range(1..=max_len),
        };
        let mut s = initial_state(lq, rng);
        for t in 0..max_len {
            s = step(lq, &th, &parts, &s, alive, &mut batch, rng);
            let fell = matches!(ending, Ending::Fall { bound, .. } if s[0].abs() > bound);
            let last = fell || t + 1 == max_len || batch.len() == steps;
            falls += fell as usize;
            batch.ends.push(StepEnd {
                boundary: last,
                terminated: fell,
            });
            if last {
                batch.bootstrap_obs.extend(s.iter().map(|&x| x as f32));
                break;
            }
        }
    }
    (batch, falls)
}

/// A linear model s' = s + (A - I) s + B a with a square-activation reward head computing
/// -(p . s^2 + q . a^2) + bias: exact for (a, b, p, q) of the problem, wrong otherwise.
fn linear_model(
    a: [[f64; N]; N],
    b: [[f64; M]; N],
    p: [f64; N],
    q: [f64; M],
    bias: f64,
) -> DynamicsModel {
    let mut dw = vec![0f32; (N + M) * N];
    for j in 0..N {
        for i in 0..N {
            dw[i * N + j] = (a[j][i] - if i == j { 1.0 } else { 0.0 }) as f32;
        }
        for i in 0..M {
            dw[(N + i) * N + j] = b[j][i] as f32;
        }
    }
    let delta = MlpWeights {
        sizes: vec![N + M, N],
        activation: Activation::Tanh,
        weights: vec![dw],
        biases: vec![vec![0.0; N]],
    };
    // hidden unit u selects s_0, s_1, a_0, a_1 of the input [s, a, s']; square; weigh
    let hidden = N + M;
    let mut w0 = vec![0f32; (2 * N + M) * hidden];
    for u in 0..hidden {
        w0[u * hidden + u] = 1.0;
    }
    let w1: Vec<f32> = p.iter().chain(&q).map(|&c| -c as f32).collect();
    let reward = MlpWeights {
        sizes: vec![2 * N + M, hidden, 1],
        activation: Activation::Square,
        weights: vec![w0, w1],
        biases: vec![vec![0.0; hidden], vec![bias as f32]],
    };
    DynamicsModel::from_parts(
        &delta,
        &reward,
        RunningNorm::new(N, false, 10.0),
        RunningNorm::new(N, false, 10.0),
        DType::F64,
    )
    .unwrap()
}

fn config(k: usize) -> AlgoConfig {
    let mut cfg = AlgoConfig::default();
    cfg.gamma = 1.0;
    cfg.policy.hidden = vec![];
    cfg.policy.normalize_obs = false;
    cfg.value.hidden = vec![8];
    cfg.value.normalize_obs = false;
    cfg.mscv.signal = Signal::Full;
    cfg.mscv.k_max = k;
    cfg.mscv.fixed_k = Some(k);
    // eta = 1 at the fixed k: a coefficient estimated from the batch (eta*) is a small bias
    cfg.mscv.eta_rule = EtaRule::Paper;
    // centering with the batch's own mean is a (tiny) bias; keep the estimator exact
    cfg.mscv.center_advantages = false;
    cfg
}

fn setup(cfg: &AlgoConfig) -> (GaussianPolicy, ValueFunction) {
    let mut rng = ChaCha8Rng::seed_from_u64(42);
    let policy = GaussianPolicy::new(&cfg.policy, N, M, DType::F64, &mut rng).unwrap();
    policy.set_flat(&theta0()).unwrap();
    // an arbitrary value function: any V leaves the estimator unbiased
    let value = ValueFunction::new(&cfg.value, N, DType::F64, &mut rng).unwrap();
    (policy, value)
}

struct Moments {
    sum: Vec<f64>,
    sq: Vec<f64>,
    n: usize,
}

impl Moments {
    fn new(d: usize) -> Self {
        Moments {
            sum: vec![0.0; d],
            sq: vec![0.0; d],
            n: 0,
        }
    }
    fn push(&mut self, g: &[f64]) {
        for i in 0..g.len() {
            self.sum[i] += g[i];
            self.sq[i] += g[i] * g[i];
        }
        self.n += 1;
    }
    fn mean(&self) -> Vec<f64> {
        self.sum.iter().map(|s| s / self.n as f64).collect()
    }
    fn var(&self) -> Vec<f64> {
        let m = self.mean();
        self.sq
            .iter()
            .zip(&m)
            .map(|(s, m)| (s / self.n as f64 - m * m) * self.n as f64 / (self.n - 1) as f64)
            .collect()
    }
    fn z(&self, truth: &[f64]) -> Vec<f64> {
        let (m, v) = (self.mean(), self.var());
        (0..m.len())
            .map(|i| (m[i] - truth[i]) / (v[i] / self.n as f64).sqrt())
            .collect()
    }
}

fn fmt(v: &[f64]) -> String {
    v.iter()
        .map(|x| format!("{x:+.2}"))
        .collect::<Vec<_>>()
        .join(" ")
}

/// Wrong dynamics and wrong reward weights, with the reward offset `bias`.
fn wrong_model_with_bias(lq: &Lq, bias: f64) -> DynamicsModel {
    linear_model(
        [
            [lq.a[0][0] + 0.15, lq.a[0][1] - 0.1],
            [lq.a[1][0] + 0.1, lq.a[1][1] + 0.05],
        ],
        [
            [lq.b[0][0] * 1.3, 0.2],
            [lq.b[1][0] - 0.1, lq.b[1][1] * 0.7],
        ],
        [lq.p[0] * 1.5, lq.p[1] * 0.6],
        [lq.q[0] * 0.5, lq.q[1] * 2.0],
        bias,
    )
}

/// Wrong dynamics, wrong reward weights and a reward offset.
fn wrong_model(lq: &Lq) -> DynamicsModel {
    wrong_model_with_bias(lq, 0.3)
}

#[test]
fn g1_plus_g2_is_unbiased_even_with_a_deliberately_wrong_model() {
    let lq = problem(0.05);
    let truth = true_gradient(&lq);
    let wrong = wrong_model(&lq);
    let exact = linear_model(lq.a, lq.b, lq.p, lq.q, 0.0);
    let batches = 2500;
    let episodes = 8;
    let mut cases = vec![("wrong model, k = 2, recorded eps", config(2), &wrong, 0.0)];
    let mut fresh = config(2);
    fresh.mscv.noise = RolloutNoise::Fresh;
    fresh.mscv.draws = 4;
    cases.push(("wrong model, k = 2, 4 fresh draws", fresh, &wrong, 0.0));
    cases.push((
        "exact mean model, k = 3, recorded eps",
        config(3),
        &exact,
        0.0,
    ));
    let mut lambda = config(3);
    lambda.mscv.cv_form = CvForm::Lambda;
    lambda.gae_lambda = 0.8;
    cases.push((
        "wrong model, k = 3, lambda-matched control variate",
        lambda,
        &wrong,
        0.0,
    ));
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    for (name, cfg, model, _) in cases {
        let (policy, value) = setup(&cfg);
        let estimator = Estimator::new(&cfg, &policy, &value);
        let (mut g, mut g2, mut lr) = (Moments::new(8), Moments::new(8), Moments::new(8));
        for _ in 0..batches {
            let batch = simulate(&lq, episodes, &mut rng);
            let e = estimator.gradient(&batch, ControlVariate::Model(model), &mut rng, true);
            g.push(&e.g);
            g2.push(e.g2.as_ref().unwrap());
            let e = estimator.gradient(&batch, ControlVariate::None, &mut rng, false);
            lr.push(&e.g);
        }
        let (z, z2, zlr) = (g.z(&truth), g2.z(&truth), lr.z(&truth));
        println!("{name}: {batches} batches of {} steps", episodes * H);
        println!("  true gradient      {}", fmt(&truth));
        println!("  mean G1 + G2       {}", fmt(&g.mean()));
        println!("  z of G1 + G2       {}", fmt(&z));
        println!("  z of likelihood ratio alone {}", fmt(&zlr));
        println!(
            "  z of G2 alone (the model's gradient, biased) {}",
            fmt(&z2)
        );
        assert!(
            z.iter().all(|z| z.abs() < 3.0),
            "{name}: G1 + G2 biased: z = {z:?}"
        );
        assert!(
            zlr.iter().all(|z| z.abs() < 3.0),
            "{name}: likelihood ratio biased: z = {zlr:?}"
        );
        // the test has the power to see a bias of the size the correction removes
        assert!(
            z2.iter().any(|z| z.abs() > 6.0),
            "{name}: G2 alone indistinguishable from the truth"
        );
    }
}

#[test]
fn with_an_exact_model_the_lambda_matched_control_variate_is_the_first_k_td_residuals() {
    // deterministic dynamics: the embedding reproduces every real trajectory, so A-bar is
    // sum_{j<k'} (gamma lambda)^j delta_{t+j} of the real rewards and values
    let lq = problem(0.0);
    let exact = linear_model(lq.a, lq.b, lq.p, lq.q, 0.0);
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    for k in [1, 3, H + 2] {
        let mut cfg = config(k);
        cfg.gamma = 0.9;
        cfg.gae_lambda = 0.7;
        cfg.mscv.cv_form = CvForm::Lambda;
        cfg.mscv.signal = Signal::Gae;
        // the toy ends every episode at its fixed horizon, a function of t alone: stopping
        // there (the realized reading) is unbiased here, and only it reproduces the trajectory
        cfg.mscv.episode_end = EpisodeEnd::Realized;
        let (policy, value) = setup(&cfg);
        let estimator = Estimator::new(&cfg, &policy, &value);
        let batch = simulate(&lq, 6, &mut rng);
        let e = estimator.gradient(&batch, ControlVariate::Model(&exact), &mut rng, false);
        let sv = value.step_values(&batch).unwrap();
        let left = batch.steps_left();
        let gl = cfg.gamma * cfg.gae_lambda;
        for t in 0..batch.len() {
            let want: f64 = (0..k.min(left[t]))
                .map(|j| {
                    let i = t + j;
                    let delta = batch.rewards[i] as f64 + cfg.gamma * sv.v_next[i] - sv.v[i];
                    gl.powi(j as i32) * delta
                })
                .sum();
            assert!(
                (e.a_bar[t] - want).abs() < 1e-4 * (1.0 + want.abs()),
                "k = {k}, t = {t}: A-bar {} vs {want}",
                e.a_bar[t]
            );
        }
    }
}

#[test]
fn with_an_exact_model_the_variance_is_far_below_the_likelihood_ratio_estimators() {
    // deterministic dynamics: the exact model reproduces every real trajectory
    let lq = problem(0.0);
    let exact = linear_model(lq.a, lq.b, lq.p, lq.q, 0.0);
    let batches = 1500;
    let episodes = 8;
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let mut ratios = Vec::new();
    for k in [2, H] {
        let mut cfg = config(k);
        // a fixed horizon (a function of t alone) ends every episode: see above
        cfg.mscv.episode_end = EpisodeEnd::Realized;
        let (policy, value) = setup(&cfg);
        let estimator = Estimator::new(&cfg, &policy, &value);
        let (mut g, mut lr) = (Moments::new(8), Moments::new(8));
        for _ in 0..batches {
            let batch = simulate(&lq, episodes, &mut rng);
            let e = estimator.gradient(&batch, ControlVariate::Model(&exact), &mut rng, false);
            g.push(&e.g);
            let e = estimator.gradient(&batch, ControlVariate::None, &mut rng, false);
            lr.push(&e.g);
        }
        let (v, vlr) = (g.var(), lr.var());
        let ratio = v.iter().sum::<f64>() / vlr.iter().sum::<f64>();
        let per: Vec<f64> = v.iter().zip(&vlr).map(|(a, b)| a / b).collect();
        println!(
            "exact model, k = {k}: total variance ratio MSCV / likelihood ratio = {ratio:.4} \
             (per parameter {})",
            per.iter()
                .map(|x| format!("{x:.3}"))
                .collect::<Vec<_>>()
                .join(" ")
        );
        ratios.push(ratio);
    }
    assert!(ratios[0] < 0.5, "k = 2: variance ratio {}", ratios[0]);
    assert!(ratios[1] < 0.05, "k = H: variance ratio {}", ratios[1]);
}

#[test]
fn the_learner_improves_the_expected_return_with_either_algorithm() {
    use mscv_algo::{Algo, Learner, ValueTrainer};
    let lq = problem(0.05);
    let exact = linear_model(lq.a, lq.b, lq.p, lq.q, 0.0);
    for algo in [Algo::Trpo, Algo::Mscv] {
        let mut cfg = AlgoConfig::default();
        cfg.policy.hidden = vec![];
        cfg.policy.normalize_obs = false;
        cfg.value.hidden = vec![16];
        let mut learner = Learner::with_dtype(cfg.clone(), N, M, DType::F64, 3).unwrap();
        learner.policy().set_flat(&theta0()).unwrap();
        let mut values = ValueTrainer::new(&cfg, N, DType::F64, 4).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let start = exact_return(&lq, &theta0());
        let mut accepted = 0;
        for _ in 0..12 {
            let theta = learner.policy().flat().unwrap();
            let mut batch = simulate_with(&lq, &theta, 40, &mut rng);
            batch.policy_version = learner.version();
            let stats = learner
                .update(&batch, &exact, values.value(), algo)
                .unwrap();
            assert!(stats.kl <= cfg.trpo.max_kl);
            accepted += stats.accepted as usize;
            values.fit_on_policy(&batch).unwrap();
        }
        let end = exact_return(&lq, &learner.policy().flat().unwrap());
        println!(
            "{algo:?}: exact expected return {start:.3} -> {end:.3}, {accepted}/12 steps accepted"
        );
        assert!(
            end > start + 0.1 * start.abs(),
            "{algo:?}: {start} -> {end}"
        );
    }
}

#[test]
fn the_model_error_along_real_trajectories_is_zero_for_the_exact_model_only() {
    // deterministic dynamics: with recorded noise the exact model's embedding is the trajectory
    let lq = problem(0.0);
    let exact = linear_model(lq.a, lq.b, lq.p, lq.q, 0.0);
    let wrong = wrong_model(&lq);
    let cfg = config(3);
    let (policy, value) = setup(&cfg);
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let batch = simulate(&lq, 8, &mut rng);
    let errors = |cfg: &AlgoConfig, model| {
        let estimator = Estimator::new(cfg, &policy, &value);
        let e = estimator.gradient(
            &batch,
            ControlVariate::Model(model),
            &mut rng.clone(),
            false,
        );
        e.model_error
    };
    let (good, bad) = (errors(&cfg, &exact), errors(&cfg, &wrong));
    assert_eq!(good.len(), 3);
    assert_eq!(bad.len(), 3);
    for (j, (g, b)) in good.iter().zip(&bad).enumerate() {
        assert!(
            g.state_nmse < 1e-8 && g.reward_nmse < 1e-8,
            "exact model, step {}: {g:?}",
            j + 1
        );
        assert!(
            b.state_nmse > 1e-3 && b.reward_nmse > 1e-3,
            "wrong model, step {}: {b:?}",
            j + 1
        );
    }
    // errors compound along the embedding
    assert!(bad[2].state_nmse > bad[0].state_nmse, "{bad:?}");
    // with fresh noise only the first step follows the real trajectory: only it is measured
    let mut fresh = cfg.clone();
    fresh.mscv.noise = RolloutNoise::Fresh;
    let first = errors(&fresh, &exact);
    assert_eq!(first.len(), 1, "{first:?}");
    assert!(first[0].state_nmse < 1e-8, "{first:?}");
}

#[test]
fn where_episodes_end_by_their_state_only_a_qbar_that_imagines_past_the_end_is_unbiased() {
    // an alive bonus of 3 per step: the realized end's jump is the bonus it stops counting
    let alive = 3.0;
    let batches = 2000;
    // The likelihood-ratio estimator (eta = 0) is unbiased whatever ends the episodes, so
    // MSCV is unbiased iff the per-batch difference d = g_MSCV - g_LR, the control variate's
    // own contribution G2 - eta grad log pi A-bar, has mean zero. The paired z-score of d
    // sees a bias far below either estimator's own noise.
    let lq = problem(0.05);
    let exact = linear_model(lq.a, lq.b, lq.p, lq.q, alive);
    // the alive bonus that the model's reward head must learn, learnt wrong
    let wrong = wrong_model_with_bias(&lq, 0.7 * alive);
    let fall = Ending::Fall {
        bound: 0.8,
        max_len: 6,
    };
    let truncate = Ending::Truncate { max_len: 7 };
    let rule = vec![HealthyBound {
        index: 0,
        lo: Some(-0.8),
        hi: Some(0.8),
        width: 0.1,
    }];
    let steps = 32;
    // (name, ending, end, model, k, whether the test must see a bias)
    let cases = [
        (
            "falls, exact model, k = 2, realized end",
            fall,
            EpisodeEnd::Realized,
            &exact,
            2,
            true,
        ),
        (
            "falls, wrong model, k = 3, realized end",
            fall,
            EpisodeEnd::Realized,
            &wrong,
            3,
            true,
        ),
        (
            "falls, exact model, k = 2, imagine",
            fall,
            EpisodeEnd::Imagine,
            &exact,
            2,
            false,
        ),
        (
            "falls, wrong model, k = 3, imagine",
            fall,
            EpisodeEnd::Imagine,
            &wrong,
            3,
            false,
        ),
        (
            "falls, wrong model, k = 3, continuation",
            fall,
            EpisodeEnd::Continuation,
            &wrong,
            3,
            false,
        ),
        (
            "truncated at varying lengths, wrong model, k = 3, realized end",
            truncate,
            EpisodeEnd::Realized,
            &wrong,
            3,
            false,
        ),
        (
            "truncated at varying lengths, wrong model, k = 3, imagine",
            truncate,
            EpisodeEnd::Imagine,
            &wrong,
            3,
            false,
        ),
    ];
    let mut rng = ChaCha8Rng::seed_from_u64(17);
    for (name, ending, end, model, k, biased) in cases {
        let mut cfg = config(k);
        cfg.mscv.episode_end = end;
        cfg.mscv.continuation.bounds = rule.clone();
        let (policy, value) = setup(&cfg);
        let (mut d, mut lr) = (Moments::new(8), Moments::new(8));
        let mut falls = 0;
        for _ in 0..batches {
            let (batch, f) = simulate_ending(&lq, steps, ending, alive, &mut rng);
            falls += f;
            let est = |cv| {
                mscv::estimate(&cfg, &policy, &batch, cv, &value, &mut rng.clone(), false)
                    .unwrap()
                    .0
            };
            let (g, g_lr) = (
                est(ControlVariate::Model(model)).g,
                est(ControlVariate::None).g,
            );
            d.push(&g.iter().zip(&g_lr).map(|(a, b)| a - b).collect::<Vec<_>>());
            lr.push(&g_lr);
        }
        let z = d.z(&[0.0; 8]);
        let worst = z.iter().fold(0.0f64, |m, z| m.max(z.abs()));
        println!(
            "{name}: {batches} batches of {steps} steps, {:.2} falls per batch",
            falls as f64 / batches as f64
        );
        println!("  mean g_LR             {}", fmt(&lr.mean()));
        println!("  mean g_MSCV - g_LR    {}", fmt(&d.mean()));
        println!("  z of the difference   {}  (max |z| {worst:.1})", fmt(&z));
        if biased {
            assert!(
                worst > 6.0,
                "{name}: the bias of the realized end is invisible: z = {z:?}"
            );
        } else {
            assert!(worst < 3.5, "{name}: G1 + G2 biased: z = {z:?}");
        }
    }
}
