//! Every hyperparameter of the algorithm, one documented field each.
//!
//! `Default` is the paper's setting (section 6) where the paper gives one, and ALGORITHM.md's
//! where it does not; fields the paper is silent on say where their default comes from.
//! Every struct rejects unknown fields so that a misspelt key in a TOML file is an error, not a
//! silently ignored setting. [`AlgoConfig::validate`] checks ranges once, at start.

use serde::{Deserialize, Serialize};

use crate::error::{AlgoError, Result};
use crate::nets::Activation;

/// The whole algorithm's configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AlgoConfig {
    /// Discount factor gamma (paper, section 6: 0.995).
    pub gamma: f64,
    /// GAE lambda. The paper is silent; 0.97 is what the sb3-contrib reference in ALGORITHM.md
    /// used with the paper's other settings.
    pub gae_lambda: f64,
    pub policy: PolicyConfig,
    pub value: ValueConfig,
    pub model: ModelConfig,
    pub mscv: MscvConfig,
    pub trpo: TrpoConfig,
    /// Measure the gradient's quality every iteration (0: off): the batch is also split into
    /// this many disjoint sub-batches of whole trajectories, each gives its own g and search
    /// direction, and `quality/*` in metrics.csv reports their agreement with the whole batch's
    /// (see `quality::GradientQuality`). Costs this many extra gradient estimates per
    /// iteration; changes nothing the update does.
    pub gradient_splits: usize,
}

impl Default for AlgoConfig {
    fn default() -> Self {
        AlgoConfig {
            gamma: 0.995,
            gae_lambda: 0.97,
            policy: PolicyConfig::default(),
            value: ValueConfig::default(),
            model: ModelConfig::default(),
            mscv: MscvConfig::default(),
            trpo: TrpoConfig::default(),
            gradient_splits: 0,
        }
    }
}

/// The Gaussian policy pi_theta: a = mu_theta(s) + exp(log_std) * eps.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PolicyConfig {
    /// Hidden layer widths of mu (paper: [64, 64]). Empty gives a linear policy.
    pub hidden: Vec<usize>,
    /// Hidden activation of mu.
    pub activation: Activation,
    /// Initial value of every entry of the state-independent log_std.
    pub log_std_init: f64,
    /// Gain of the orthogonal initialisation of mu's output layer. 0.01 makes the initial mean
    /// nearly zero, as in the OpenAI baselines / sb3 TRPO policies.
    pub output_gain: f64,
    /// Running observation normalization (ALGORITHM.md, "obs normalizer").
    pub normalize_obs: bool,
    /// Normalized observations are clipped to +-`obs_clip`.
    pub obs_clip: f64,
}

impl Default for PolicyConfig {
    fn default() -> Self {
        PolicyConfig {
            hidden: vec![64, 64],
            activation: Activation::Tanh,
            log_std_init: 0.0,
            output_gain: 0.01,
            normalize_obs: true,
            obs_clip: 10.0,
        }
    }
}

/// Adam's constants.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AdamConfig {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    /// Clip the gradient to this global L2 norm before the step; `None` = no clipping.
    pub max_grad_norm: Option<f64>,
}

impl Default for AdamConfig {
    fn default() -> Self {
        AdamConfig {
            lr: 1e-3,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            max_grad_norm: None,
        }
    }
}

/// The value function V_psi and both ways of fitting it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ValueConfig {
    /// Hidden layer widths (paper: [64, 64]).
    pub hidden: Vec<usize>,
    pub activation: Activation,
    /// The value net keeps its own running observation statistics (see `normalizer`).
    pub normalize_obs: bool,
    pub obs_clip: f64,
    /// Fit the net on targets normalized by their running mean and std, V = std * net +
    /// mean, rescaling the last layer whenever the statistics move so that V is unchanged
    /// (PopArt, van Hasselt et al. 2016). The paper is silent; without it Adam at lr 1e-3
    /// needs thousands of steps to reach returns in the hundreds (Hopper, gamma 0.995).
    pub normalize_returns: bool,
    /// Adam for both fits. lr 1e-3 as sb3's TRPO critic.
    pub adam: AdamConfig,
    /// Off-policy fit (Algorithm 2): importance weights are truncated at `w_max`.
    pub w_max: f64,
    /// Polyak factor sigma of the target net: psi' <- sigma psi' + (1 - sigma) psi.
    pub polyak: f64,
    /// Transitions per off-policy step. Used by whoever samples replay; the trainer takes
    /// whatever batch it is given.
    pub minibatch: usize,
    /// On-policy fit of the TRPO baseline: epochs over the batch's GAE returns (sb3-contrib
    /// TRPO: `n_critic_updates` = 10).
    pub onpolicy_epochs: usize,
    /// On-policy fit minibatch size (sb3-contrib TRPO: `batch_size` = 128).
    pub onpolicy_minibatch: usize,
}

impl Default for ValueConfig {
    fn default() -> Self {
        ValueConfig {
            hidden: vec![64, 64],
            activation: Activation::Tanh,
            normalize_obs: true,
            obs_clip: 10.0,
            normalize_returns: true,
            adam: AdamConfig::default(),
            w_max: 5.0,
            polyak: 0.995,
            minibatch: 256,
            onpolicy_epochs: 10,
            onpolicy_minibatch: 128,
        }
    }
}

/// The residual multi-step dynamics model and its reward head.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ModelConfig {
    /// Hidden widths of both the delta net D and the reward head R (ALGORITHM.md: 2x200).
    pub hidden: Vec<usize>,
    /// ReLU (default: the paper follows Nagabandi et al., who use ReLU) or tanh.
    pub activation: Activation,
    /// The model keeps its own running statistics of observations and deltas.
    pub normalize: bool,
    pub obs_clip: f64,
    /// Weight alpha of the reward loss (paper: 10).
    pub alpha: f64,
    /// Window length K of the multi-step loss (ALGORITHM.md: 4). The trainer accepts any K
    /// it is given; samplers use this.
    pub window: usize,
    /// Windows per training step.
    pub minibatch: usize,
    /// Adam for the model; gradients through a K-step unroll are clipped at norm 10.
    pub adam: AdamConfig,
    /// Steps of pretraining on the initial policy's data (Algorithm 1).
    pub pretrain_steps: usize,
}

impl Default for ModelConfig {
    fn default() -> Self {
        ModelConfig {
            hidden: vec![200, 200],
            activation: Activation::Relu,
            normalize: true,
            obs_clip: 10.0,
            alpha: 10.0,
            window: 4,
            minibatch: 256,
            adam: AdamConfig {
                max_grad_norm: Some(10.0),
                ..AdamConfig::default()
            },
            pretrain_steps: 2000,
        }
    }
}

/// Which policy update to run (ALGORITHM.md step 7: `--algo mscv | trpo`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Algo {
    /// TRPO on G1 + G2 with the model-based control variate.
    Mscv,
    /// The baseline: the same update with eta forced to 0.
    Trpo,
}

impl Algo {
    pub fn name(self) -> &'static str {
        match self {
            Algo::Mscv => "mscv",
            Algo::Trpo => "trpo",
        }
    }
}

/// Which real-trajectory learning signal A^ drives the update (ALGORITHM.md step 1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Signal {
    /// GAE(gamma, lambda) with V_psi.
    Gae,
    /// Q^_k - V (section 4), with the same k as the model rollout it is paired with.
    Kstep,
    /// Monte Carlo return - V (bootstrapped only at truncation): the unbiased variant.
    Full,
}

/// Where the noise of the imagined steps after t comes from (ALGORITHM.md step 5).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RolloutNoise {
    /// The real trajectory's recorded eps: with an exact model the embedding reproduces it.
    Recorded,
    /// The mean over `draws` fresh standard normal draws for the steps after t
    /// (Algorithm 1's "multiple random model roll-outs"). Step t keeps its recorded eps_t,
    /// so a'_t = a_t and the control variate is evaluated at the real action.
    Fresh,
}

/// What Q-bar does where the real trajectory *terminated* within k steps of t (ALGORITHM.md
/// step 2 and its correction). Time-limit truncation and batch cuts depend only on t, not on
/// a_t, so every variant stops there at k' = min(k, steps left) and bootstraps with V.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum EpisodeEnd {
    /// The spec's first reading: the rollout stops at the real termination (k' = steps left)
    /// with no bootstrap. Whether the real episode terminates after a_t is a function of a_t,
    /// so this Q-bar jumps at the termination boundary; G2 never sees the jump that G1
    /// subtracts, and G1 + G2 is biased on the last k rows of every terminated episode (the
    /// terminating toys of algo/tests/linear_quadratic.rs measure it). Kept for comparison.
    Realized,
    /// Imagine all k steps past a real termination, with fresh noise where no recorded eps
    /// exists, and always bootstrap at the imagined state: Q-bar depends on (s_t, a_t, noise)
    /// only, and the noise is independent of a_t, so eq. 5's identity holds.
    Imagine,
    /// As `imagine`, with each imagined step weighted by a differentiable continuation:
    /// Q-bar = r'_0 + gamma c(s'_1) (r'_1 + gamma c(s'_2) V(s'_2)), c the task's own
    /// termination rule smoothed ([`Continuation`]; a task that never terminates has c = 1).
    /// The pathwise gradient then carries the "don't fall" signal through c.
    Continuation,
}

/// Where the imagined rollout's transitions and rewards come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ModelSource {
    /// The learned multi-step dynamics model (ALGORITHM.md): the method.
    Learned,
    /// The simulator itself, stepped from each imagined observation, its derivatives from
    /// forward differences of whole environment steps (`crate::exact`): what a perfect model
    /// buys. The value function stays the learned one. Needs a task whose observation
    /// determines its next step (every task but Ant).
    Exact,
}

/// One bound of a task's healthy region, in observation coordinates: the episode continues
/// while `lo < obs[index] < hi` for every bound.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HealthyBound {
    pub index: usize,
    pub lo: Option<f64>,
    pub hi: Option<f64>,
    /// The width of the smoothed edge, in the coordinate's own units: c falls from 0.73 to
    /// 0.27 across two widths around the bound (a logistic sigmoid of distance / width).
    pub width: f64,
}

/// The task's termination rule as [`EpisodeEnd::Continuation`] smooths it:
/// c(s) = prod over bounds of sigmoid((s_i - lo) / width) sigmoid((hi - s_i) / width).
/// Empty: c = 1 (a task that never terminates, or one whose rule is not known).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Continuation {
    pub bounds: Vec<HealthyBound>,
}

/// How eta, the control variate's coefficient, is chosen (ALGORITHM.md step 3).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum EtaRule {
    /// The paper's: the largest k with Cov(A^, A-bar^(k)) > 0, eta = 1; none: eta = 0. Cov > 0
    /// alone admits a control variate that adds variance unless Cov > Var(A-bar) / 2.
    Paper,
    /// The variance-minimizing coefficient eta* = Cov(A^, A-bar) / Var(A-bar) clipped to
    /// [0, 1], at the k whose A-bar^(k) correlates best with A^ (the largest variance
    /// reduction, 1 - corr^2 where eta* is not clipped).
    Optimal,
}

/// What the imagined rollout's control variate is (ALGORITHM.md step 3).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CvForm {
    /// The paper's Q-bar^(k): k imagined rewards and the value at s'_{t+k}.
    Qbar,
    /// The lambda-matched form, meant for the `gae` signal (any signal keeps it unbiased):
    /// A-bar = sum_{j<k} (gamma lambda)^j
    /// delta'_{t+j}, the imagined TD residuals delta'_i = r'_i + gamma V(s'_{i+1}) - V(s'_i),
    /// weighted as GAE weighs the real ones; lambda = 1 gives Q-bar^(k) - V. Its G2 is its
    /// pathwise gradient, unbiased by the same identity (paper eq. 5).
    Lambda,
}

/// A named estimator: the values it gives `signal`, `k_max`, `eta_rule`, `cv_form` and
/// `refine_value` (ALGORITHM.md step 1-3 and the project's deviations, docs/DEVIATIONS.md).
/// The default estimator is `refined`'s, chosen on the evidence of results/cv-study.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Preset {
    /// The paper's estimator exactly: the k-step return as signal, Q-bar^(k), k_max 2, the
    /// covariance test with eta = 1; past a real termination Q-bar imagines on (`imagine`:
    /// the paper is silent there, and with eta = 1 the continuation's A-bar, which the k-step
    /// signal does not carry, doubled the signal's variance on Hopper, results/cv-study 4.4).
    Paper,
    /// The first implementation's: GAE(gamma, lambda) as signal, the paper's Q-bar^(k),
    /// k_max 2, the covariance test with eta = 1, the off-policy value function alone;
    /// `imagine` past a termination, as `paper` (the same eta rule).
    Gae,
    /// The default: `gae` with the variance-minimizing eta* and the off-policy value function
    /// refined on each batch by the TRPO baseline's on-policy epochs, and the continuation
    /// Q-bar past a termination.
    Refined,
}

impl Preset {
    pub const ALL: [Preset; 3] = [Preset::Paper, Preset::Gae, Preset::Refined];
    pub const NAMES: [&'static str; 3] = ["paper", "gae", "refined"];

    pub fn name(self) -> &'static str {
        match self {
            Preset::Paper => "paper",
            Preset::Gae => "gae",
            Preset::Refined => "refined",
        }
    }

    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|p| p.name() == name)
    }

    /// The estimator fields this preset sets, as `[mscv]` TOML values.
    pub fn fields(self) -> toml::Table {
        let text = match self {
            Preset::Paper => {
                r#"signal = "kstep"
k_max = 2
eta_rule = "paper"
cv_form = "qbar"
refine_value = false
episode_end = "imagine""#
            }
            Preset::Gae => {
                r#"signal = "gae"
k_max = 2
eta_rule = "paper"
cv_form = "qbar"
refine_value = false
episode_end = "imagine""#
            }
            Preset::Refined => {
                r#"signal = "gae"
k_max = 2
eta_rule = "optimal"
cv_form = "qbar"
refine_value = true
episode_end = "continuation""#
            }
        };
        text.parse().expect("preset fields are valid TOML")
    }

    /// The default estimator with this preset's fields.
    pub fn config(self) -> MscvConfig {
        let mut t = self.fields();
        t.insert("preset".into(), toml::Value::String(self.name().into()));
        t.try_into().expect("preset fields deserialize")
    }
}

/// Fills an `[mscv]` table from its `preset` key: every estimator field the preset sets and
/// the table does not give itself. An unknown preset name is left for deserialization to
/// report.
pub fn expand_preset(mscv: &mut toml::Table) {
    let Some(preset) = mscv
        .get("preset")
        .and_then(|v| v.as_str())
        .and_then(Preset::from_name)
    else {
        return;
    };
    for (k, v) in preset.fields() {
        mscv.entry(k).or_insert(v);
    }
}

/// [`expand_preset`] on the `[mscv]` table of an `[algorithm]` table, if any.
pub fn expand_algorithm_presets(algorithm: &mut toml::Table) {
    if let Some(toml::Value::Table(m)) = algorithm.get_mut("mscv") {
        expand_preset(m);
    }
}

/// The MSCV estimator.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MscvConfig {
    /// The named estimator these fields started from (recorded; the fields below are what
    /// runs). In a config file, `preset = "paper"` fills every estimator field not given
    /// beside it.
    pub preset: Option<Preset>,
    /// Largest model rollout tried by the dynamic rollout (paper: k = 2 was best).
    pub k_max: usize,
    /// Use exactly this k instead of the covariance test (with eta = 1 under the paper's rule,
    /// eta* under the optimal one); `None` = dynamic.
    pub fixed_k: Option<usize>,
    pub signal: Signal,
    /// How eta is chosen (paper: the covariance test, eta = 1; default: eta*, which never
    /// raises the signal's variance).
    pub eta_rule: EtaRule,
    /// The control variate's form (paper: Q-bar^(k)).
    pub cv_form: CvForm,
    pub noise: RolloutNoise,
    /// What Q-bar does where the real episode terminated within k steps ([`EpisodeEnd`]).
    pub episode_end: EpisodeEnd,
    /// The smoothed termination rule of `episode_end = "continuation"`. Left empty, the
    /// learner fills it from the task (mscv_envs' healthy bounds); set it to override them.
    pub continuation: Continuation,
    /// M, the number of fresh draws when `noise = "fresh"`.
    pub draws: usize,
    /// What the imagined rollout steps: the learned dynamics model (the method), or the task's
    /// own simulator (`exact`: a perfect model, to measure what the control variate could buy
    /// with no model error; several times slower).
    pub model: ModelSource,
    /// Subtract the batch mean of A^ - eta A-bar (a constant baseline: no bias).
    pub center_advantages: bool,
    /// Ablation switch, not part of the method: `false` forces eta = 0 at every iteration
    /// while everything else stays MSCV's (the off-policy value function, the model, the
    /// covariance test, whose k, Cov and corr are still logged). It separates what the
    /// off-policy value function costs from what the control variate adds; the spec's TRPO
    /// baseline is `--algo trpo` (value fitted on-policy), not this.
    pub control_variate: bool,
    /// Before each MSCV update, a copy of the off-policy value function is fitted on the
    /// batch's lambda-returns with the TRPO baseline's on-policy epochs, and the copy serves
    /// this update only (the off-policy one trains on, as Algorithm 2 says). On by default:
    /// the paper's off-policy V alone left MSCV behind TRPO (results/cv-study: Hopper 57
    /// against 44 iterations, Swimmer 80 against 29). Fitting V on the batch it is then a
    /// baseline for pulls the advantages toward zero a little; TRPO fits after its update for
    /// that reason, but MSCV's V must be the one the control variate was built with.
    pub refine_value: bool,
}

impl MscvConfig {
    /// Sets the fields `preset` names (the others stay) and records it.
    pub fn apply_preset(&mut self, preset: Preset) {
        let p = preset.config();
        self.preset = Some(preset);
        self.signal = p.signal;
        self.k_max = p.k_max;
        self.eta_rule = p.eta_rule;
        self.cv_form = p.cv_form;
        self.refine_value = p.refine_value;
        self.episode_end = p.episode_end;
        self.fixed_k = None;
    }
}

impl Default for MscvConfig {
    fn default() -> Self {
        MscvConfig {
            preset: None,
            k_max: 2,
            fixed_k: None,
            signal: Signal::Gae,
            eta_rule: EtaRule::Optimal,
            cv_form: CvForm::Qbar,
            noise: RolloutNoise::Recorded,
            episode_end: EpisodeEnd::Continuation,
            continuation: Continuation::default(),
            draws: 1,
            model: ModelSource::Learned,
            center_advantages: true,
            control_variate: true,
            refine_value: true,
        }
    }
}

/// The TRPO step (ALGORITHM.md step 6).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrpoConfig {
    /// Trust region delta: mean KL(pi_old || pi_theta) <= delta.
    pub max_kl: f64,
    /// Conjugate gradient iterations.
    pub cg_iters: usize,
    /// Damping lambda: CG solves (F + lambda I) x = g, and the step size uses the same
    /// damped product, as OpenAI baselines and sb3-contrib do.
    pub cg_damping: f64,
    /// CG stops early when the squared residual falls below this.
    pub cg_residual_tol: f64,
    /// Fraction of the batch the Fisher is evaluated on, evenly spaced (OpenAI baselines
    /// uses every 5th sample, i.e. 0.2). 1.0 = the whole batch.
    pub fisher_fraction: f64,
    /// Backtracking line search: at most this many trials.
    pub line_search_steps: usize,
    /// Trial j uses 0.5^j (this factor to the j) of the full step.
    pub backtrack: f64,
}

impl Default for TrpoConfig {
    fn default() -> Self {
        TrpoConfig {
            max_kl: 0.01,
            cg_iters: 10,
            cg_damping: 0.1,
            cg_residual_tol: 1e-10,
            fisher_fraction: 0.2,
            line_search_steps: 10,
            backtrack: 0.5,
        }
    }
}

fn check(ok: bool, field: &'static str, reason: &str) -> Result<()> {
    if ok {
        Ok(())
    } else {
        Err(AlgoError::InvalidConfig {
            field,
            reason: reason.to_string(),
        })
    }
}

fn check_adam(a: &AdamConfig, field: &'static str) -> Result<()> {
    check(a.lr > 0.0 && a.lr.is_finite(), field, "lr must be positive")?;
    check(
        (0.0..1.0).contains(&a.beta1) && (0.0..1.0).contains(&a.beta2),
        field,
        "betas must be in [0, 1)",
    )?;
    check(a.eps > 0.0, field, "eps must be positive")?;
    check(
        a.max_grad_norm.is_none_or(|g| g > 0.0),
        field,
        "max_grad_norm must be positive",
    )
}

fn check_hidden(h: &[usize], field: &'static str) -> Result<()> {
    check(
        h.iter().all(|&w| w > 0),
        field,
        "hidden widths must be positive",
    )
}

impl AlgoConfig {
    /// Checks every range once; the first violation is named.
    pub fn validate(&self) -> Result<()> {
        check(
            self.gamma > 0.0 && self.gamma <= 1.0,
            "gamma",
            "must be in (0, 1]",
        )?;
        check(
            (0.0..=1.0).contains(&self.gae_lambda),
            "gae_lambda",
            "must be in [0, 1]",
        )?;
        check(
            self.gradient_splits != 1 && self.gradient_splits <= 64,
            "gradient_splits",
            "must be 0 (off) or 2 to 64",
        )?;
        let p = &self.policy;
        check_hidden(&p.hidden, "policy.hidden")?;
        check(
            p.log_std_init.is_finite(),
            "policy.log_std_init",
            "must be finite",
        )?;
        check(
            p.output_gain > 0.0,
            "policy.output_gain",
            "must be positive",
        )?;
        check(p.obs_clip > 0.0, "policy.obs_clip", "must be positive")?;
        let v = &self.value;
        check_hidden(&v.hidden, "value.hidden")?;
        check(v.obs_clip > 0.0, "value.obs_clip", "must be positive")?;
        check_adam(&v.adam, "value.adam")?;
        check(v.w_max >= 1.0, "value.w_max", "must be at least 1")?;
        check(
            (0.0..1.0).contains(&v.polyak),
            "value.polyak",
            "must be in [0, 1)",
        )?;
        check(v.minibatch > 0, "value.minibatch", "must be positive")?;
        check(
            v.onpolicy_minibatch > 0,
            "value.onpolicy_minibatch",
            "must be positive",
        )?;
        let m = &self.model;
        check_hidden(&m.hidden, "model.hidden")?;
        check(m.obs_clip > 0.0, "model.obs_clip", "must be positive")?;
        check(m.alpha >= 0.0, "model.alpha", "must be non-negative")?;
        check(m.window > 0, "model.window", "must be positive")?;
        check(m.minibatch > 0, "model.minibatch", "must be positive")?;
        check_adam(&m.adam, "model.adam")?;
        let s = &self.mscv;
        check(s.k_max >= 1, "mscv.k_max", "must be at least 1")?;
        check(
            s.fixed_k.is_none_or(|k| k >= 1 && k <= s.k_max),
            "mscv.fixed_k",
            "must be in 1..=k_max",
        )?;
        check(s.draws >= 1, "mscv.draws", "must be at least 1")?;
        check(
            s.continuation.bounds.iter().all(|b| {
                b.width > 0.0 && b.width.is_finite() && (b.lo.is_some() || b.hi.is_some())
            }),
            "mscv.continuation",
            "every bound needs lo or hi and a positive, finite width",
        )?;

        let t = &self.trpo;
        check(t.max_kl > 0.0, "trpo.max_kl", "must be positive")?;
        check(t.cg_iters >= 1, "trpo.cg_iters", "must be at least 1")?;
        check(
            t.cg_damping >= 0.0,
            "trpo.cg_damping",
            "must be non-negative",
        )?;
        check(
            t.fisher_fraction > 0.0 && t.fisher_fraction <= 1.0,
            "trpo.fisher_fraction",
            "must be in (0, 1]",
        )?;
        check(
            t.line_search_steps >= 1,
            "trpo.line_search_steps",
            "must be at least 1",
        )?;
        check(
            t.backtrack > 0.0 && t.backtrack < 1.0,
            "trpo.backtrack",
            "must be in (0, 1)",
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_the_papers_and_valid() {
        let c = AlgoConfig::default();
        c.validate().unwrap();
        assert_eq!(c.gamma, 0.995);
        assert_eq!(c.mscv.k_max, 2);
        assert_eq!(c.model.alpha, 10.0);
        assert_eq!(c.trpo.max_kl, 0.01);
        assert_eq!(c.policy.hidden, vec![64, 64]);
    }

    #[test]
    fn validation_names_the_bad_field() {
        let mut c = AlgoConfig::default();
        c.trpo.backtrack = 1.5;
        match c.validate() {
            Err(AlgoError::InvalidConfig { field, .. }) => assert_eq!(field, "trpo.backtrack"),
            other => panic!("{other:?}"),
        }
        let mut c = AlgoConfig::default();
        c.mscv.fixed_k = Some(3);
        assert!(matches!(
            c.validate(),
            Err(AlgoError::InvalidConfig {
                field: "mscv.fixed_k",
                ..
            })
        ));
    }

    #[test]
    fn unknown_fields_are_rejected_and_missing_ones_default() {
        let c: AlgoConfig =
            serde_json::from_str(r#"{"gamma": 0.99, "mscv": {"signal": "full"}}"#).unwrap();
        assert_eq!(c.gamma, 0.99);
        assert_eq!(c.mscv.signal, Signal::Full);
        assert_eq!(c.mscv.k_max, 2);
        assert!(serde_json::from_str::<AlgoConfig>(r#"{"trpo": {"maxkl": 0.1}}"#).is_err());
    }

    #[test]
    fn a_preset_fills_the_estimator_and_fields_beside_it_win() {
        let mut t: toml::Table = "preset = \"paper\"\nk_max = 5".parse().unwrap();
        expand_preset(&mut t);
        let m: MscvConfig = t.try_into().unwrap();
        assert_eq!(m.preset, Some(Preset::Paper));
        assert_eq!(m.signal, Signal::Kstep);
        assert_eq!(m.k_max, 5);
        assert_eq!(m.eta_rule, EtaRule::Paper);
        assert_eq!(Preset::Gae.config().signal, Signal::Gae);
        assert!(!Preset::Gae.config().refine_value && !Preset::Paper.config().refine_value);
        // the default estimator is the `refined` preset's
        let mut r = Preset::Refined.config();
        r.preset = None;
        assert_eq!(r, MscvConfig::default());
        let mut d = MscvConfig::default();
        d.apply_preset(Preset::Paper);
        assert_eq!(
            (d.signal, d.k_max, d.preset, d.episode_end),
            (Signal::Kstep, 2, Some(Preset::Paper), EpisodeEnd::Imagine)
        );
        assert_eq!(MscvConfig::default().episode_end, EpisodeEnd::Continuation);
        // an unknown name is left for deserialization to refuse
        let mut t: toml::Table = "preset = \"papr\"".parse().unwrap();
        expand_preset(&mut t);
        assert!(t.try_into::<MscvConfig>().is_err());
    }
}
