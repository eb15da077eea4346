//! The training run's configuration: one struct, defaults in code (the paper's settings), loadable
//! from a TOML file, overridable by flags, validated once at start and logged resolved.

use std::net::{IpAddr, Ipv4Addr};
use std::path::{Path, PathBuf};

use mscv_algo::AlgoConfig;
use mscv_algo::config::{EpisodeEnd, HealthyBound};
use mscv_envs::EnvId;
use serde::{Deserialize, Serialize};

/// Which update rule: MSCV, or the TRPO baseline (eta forced to 0, value fitted on-policy).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum AlgoKind {
    Mscv,
    Trpo,
}

impl From<AlgoKind> for mscv_algo::Algo {
    fn from(a: AlgoKind) -> Self {
        match a {
            AlgoKind::Mscv => mscv_algo::Algo::Mscv,
            AlgoKind::Trpo => mscv_algo::Algo::Trpo,
        }
    }
}

impl AlgoKind {
    pub fn name(self) -> &'static str {
        match self {
            AlgoKind::Mscv => "mscv",
            AlgoKind::Trpo => "trpo",
        }
    }
}

/// How experience is collected.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CollectConfig {
    /// Environments per actor, stepped in lockstep by the vectorized stepper.
    pub num_envs: usize,
    /// Threads of each actor's stepper.
    pub threads: usize,
    /// Longest segment an actor writes; shorter at episode ends and policy changes.
    pub segment_len: usize,
    /// In process only: steps collected with each policy beyond `batch_steps`, inserted into
    /// replay for the model trainer but left out of the learner's batch. That is what the
    /// distributed wiring's actors do when they step past a full batch (up to
    /// `max_steps_per_version` each), so setting it compares the wirings on equal data.
    /// 0 (the default): Algorithm 1's batch and nothing more.
    pub surplus_steps: usize,
}

impl Default for CollectConfig {
    fn default() -> Self {
        CollectConfig {
            num_envs: 8,
            threads: 2,
            segment_len: 500,
            surplus_steps: 0,
        }
    }
}

/// How much the dynamics model and the value function train per collected batch
/// (Algorithm 1's inner "for n iterations" loop) and how much replay holds, in proportion to
/// the data: per 1000 environment steps and in batches, so that every batch size (Walker2d's
/// 25,000 steps as Hopper's 5,000) gets the same updates per step it collects.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ModelTrainerConfig {
    /// Model gradient steps per 1000 collected environment steps (the paper's n per batch,
    /// which it gives no number for, over the batch in thousands): 10 is 50 per 5000-step
    /// batch, 250 per Walker2d's 25,000. Rounded to whole updates per batch. 50 is what the
    /// model needs on Hopper: its loss on held-out windows of the batch stops improving after a
    /// median of 50 steps (`until_converged`), and 50 instead of 100 took as many iterations
    /// to Hopper's and Reacher's thresholds (seeds 0-2, results/budget), in ~30% less fit time.
    pub model_updates_per_1k_steps: f64,
    /// Off-policy value gradient steps per 1000 collected environment steps (neither the paper
    /// nor ALGORITHM.md gives a number). TD(0) against a Polyak 0.995 target moves information
    /// one bootstrap per ~200 steps, so at gamma 0.995 V needs thousands of steps per batch to
    /// keep up with the policy: with 100 per 5000-step batch, V explained none of Hopper's
    /// batch returns (explained variance -0.1) and MSCV stalled below 400; with 2000 (400 per
    /// 1000 steps) it explains ~0.75, about as much as TRPO's on-policy fit (results/issue3).
    /// With `--actors N` the model trainer runs `value / model` value steps per model step
    /// (its `value_steps_per_model_step`), so a batch gets the same budget.
    pub value_updates_per_1k_steps: f64,
    /// Replay capacity in batches (FIFO): the off-policy data the model and value see.
    pub replay_capacity_batches: usize,
    /// Segments older than this many policy versions are refused by replay.
    pub max_staleness: u64,
    /// In process only: model updates (each with its share of value steps) made with policy
    /// v's importance weights on the data already in replay, before batch v is collected; they
    /// do not count for batch v. The distributed model trainer trains on like this while the
    /// actors collect; 0 (the default) trains between insertion and update only, as
    /// Algorithm 1 does.
    pub updates_before_batch: usize,
    /// The budget follows the need: a batch gets at most `model_updates_per_1k_steps` updates,
    /// fewer once the model stops improving on held-out windows of that batch
    /// ([`mscv_replay::Convergence`]: `[model_trainer.until_converged]`, e.g. `min_updates = 20`,
    /// `check_every = 10`, `patience = 2`, `tolerance = 0.01`, `holdout_windows = 512`).
    /// Absent: the fixed budget. The value steps go with the model's updates, so they follow too.
    pub until_converged: Option<mscv_replay::Convergence>,
    /// Names this section had before the budget followed the data: refused by `validate`
    /// with the name that replaced each.
    #[serde(default, skip_serializing)]
    pub model_updates_per_batch: Option<toml::Value>,
    #[serde(default, skip_serializing)]
    pub value_updates_per_batch: Option<toml::Value>,
    #[serde(default, skip_serializing)]
    pub replay_capacity: Option<toml::Value>,
}

impl Default for ModelTrainerConfig {
    fn default() -> Self {
        ModelTrainerConfig {
            model_updates_per_1k_steps: 10.0,
            value_updates_per_1k_steps: 400.0,
            replay_capacity_batches: 40,
            max_staleness: 10,
            updates_before_batch: 0,
            until_converged: None,
            model_updates_per_batch: None,
            value_updates_per_batch: None,
            replay_capacity: None,
        }
    }
}

impl ModelTrainerConfig {
    /// Model updates for one batch of `batch_steps` environment steps (at least 1 where the
    /// rate is positive).
    pub fn model_updates(&self, batch_steps: usize) -> usize {
        per_batch(self.model_updates_per_1k_steps, batch_steps)
    }

    /// Value updates for one batch of `batch_steps` environment steps.
    pub fn value_updates(&self, batch_steps: usize) -> usize {
        per_batch(self.value_updates_per_1k_steps, batch_steps)
    }

    /// Value steps per model step: what the distributed model trainer interleaves so that a
    /// batch gets `value_updates` in the time it makes `model_updates` (rounded up, at least 1).
    pub fn value_steps_per_model_step(&self) -> u32 {
        let ratio = self.value_updates_per_1k_steps / self.model_updates_per_1k_steps;
        if ratio.is_finite() {
            ratio.ceil().clamp(1.0, u32::MAX as f64) as u32
        } else {
            // no model updates: every value step comes with the one model step the trainer makes
            self.value_updates(1000).clamp(1, u32::MAX as usize) as u32
        }
    }

    /// Replay capacity in environment steps for batches of `batch_steps`.
    pub fn replay_capacity_steps(&self, batch_steps: usize) -> usize {
        self.replay_capacity_batches.saturating_mul(batch_steps)
    }

    fn validate(&self) -> Result<(), ConfigError> {
        for (old, value, new) in [
            (
                "model_updates_per_batch",
                &self.model_updates_per_batch,
                "model_updates_per_1k_steps (updates per 1000 environment steps: the old number \
                 times 1000 / batch_steps)",
            ),
            (
                "value_updates_per_batch",
                &self.value_updates_per_batch,
                "value_updates_per_1k_steps (updates per 1000 environment steps: the old number \
                 times 1000 / batch_steps)",
            ),
            (
                "replay_capacity",
                &self.replay_capacity,
                "replay_capacity_batches (the old number of steps / batch_steps)",
            ),
        ] {
            if value.is_some() {
                return Err(invalid(
                    &format!("model_trainer.{old}"),
                    format!("was replaced by model_trainer.{new}"),
                ));
            }
        }
        if let Some(c) = &self.until_converged {
            c.validate()
                .map_err(|(field, why)| invalid(&format!("model_trainer.{field}"), why))?;
        }
        for (name, v) in [
            (
                "model_updates_per_1k_steps",
                self.model_updates_per_1k_steps,
            ),
            (
                "value_updates_per_1k_steps",
                self.value_updates_per_1k_steps,
            ),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(invalid(
                    &format!("model_trainer.{name}"),
                    format!("must be a finite number >= 0, got {v}"),
                ));
            }
        }
        if self.replay_capacity_batches == 0 {
            return Err(invalid(
                "model_trainer.replay_capacity_batches",
                "must hold at least one batch",
            ));
        }
        Ok(())
    }
}

fn per_batch(per_1k: f64, batch_steps: usize) -> usize {
    if per_1k <= 0.0 {
        return 0;
    }
    ((per_1k * batch_steps as f64 / 1000.0).round() as usize).max(1)
}

/// The distributed wiring: where the processes listen, how the learner reaches them, and how
/// `learner --actors N` supervises them. The in-process trainer ignores this section.
///
/// Ports are the defaults of the binaries (learner 50051, replay 50052, model trainer 50053);
/// port 0 picks a free one (what tests use, so that several runs fit on one machine).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ClusterConfig {
    /// Host every service of the run listens on. Loopback by default: reads are open to anyone
    /// who can connect, so listening beyond the machine (e.g. `0.0.0.0`) is an explicit choice,
    /// best made together with `token`.
    pub host: IpAddr,
    /// The learner's `PolicyService`.
    pub learner_port: u16,
    /// The replay service (started by the supervisor, or reached at `replay_addr`).
    pub replay_port: u16,
    /// The model trainer's `ModelService` (MSCV only).
    pub model_port: u16,
    /// Where the learner reaches replay; default `host:replay_port` (loopback when `host` is
    /// unspecified). Set it when replay runs on another machine.
    pub replay_addr: Option<String>,
    /// Where the learner reaches the model trainer; default `host:model_port`.
    pub model_addr: Option<String>,
    /// The learner's own token inline: its credential on replay (GetBatch) and the model
    /// trainer (RollBack), and what its PublishPolicy accepts. Prefer `access.token_file`
    /// (`--token-file`): `ps` shows a flag. Never written to disk or logs. With `actors`,
    /// absent means a fresh one per run directory (`cluster/secrets/`).
    #[serde(skip_serializing)]
    pub token: Option<String>,
    /// Credential files (`[cluster.access]`): `token_file`, the learner's own token;
    /// `read_token_file`, a read token (closes Act, WatchPolicy, GetPolicy, Status to callers
    /// without a credential the server knows; with `actors` every child gets it); with
    /// `actors`, `actor_tokens_file`: `IDS TOKEN` lines of remote actors, handed to replay
    /// beside the local actors' own tokens.
    pub access: mscv_proto::server::AccessConfig,
    /// Actor processes `learner` starts and supervises; 0 starts none (the learner then only
    /// serves its policy and trains from an already running replay and model trainer).
    pub actors: usize,
    /// The iceoryx2 run name shared by the actors and replay (letters, digits, `_-.`, at most 64);
    /// default: derived from the run directory and the learner's pid, unique per run.
    pub run_name: Option<String>,
    /// Model-trainer updates required after it saw policy version v before the learner uses
    /// its snapshot for batch v (Algorithm 1's n). Default: the model updates `model_trainer` gives a batch.
    pub min_model_updates: Option<u64>,
    /// Longest a single `GetBatch` call waits in replay before it answers "not ready" and the
    /// learner asks again, in milliseconds.
    pub batch_poll_ms: u64,
    /// Give up when a batch or a model snapshot takes longer than this, in seconds; 0 waits
    /// as long as it takes (progress is logged every 10 s either way).
    pub stall_timeout_secs: u64,
    /// Policy versions kept for `GetPolicy` and for `Act` calls pinned to a version.
    pub retain_versions: usize,
    /// `Act` calls the learner computes at once, on threads of their own (training's are never
    /// lent); 0: one per core. Serve Act load on `policy-server` replicas: the learner's Act is
    /// for a few clients.
    pub act_concurrency: usize,
    /// `Act` calls that may wait for a turn, each within its deadline; one more is refused
    /// with RESOURCE_EXHAUSTED. 0: four per concurrent call.
    pub act_queue: usize,
    /// Health turns NOT_SERVING when a training learner has finished no iteration for this
    /// long, in seconds (a liveness probe then restarts it), and SERVING again once one is done;
    /// 0: never. The first iteration counts from the start, model-trainer pretraining
    /// included, so keep it well above an iteration's longest wait.
    pub progress_timeout_secs: u64,
    /// First delay before restarting a crashed child, in milliseconds; doubles per consecutive
    /// crash up to 10 s.
    pub restart_backoff_ms: u64,
    /// A child that ran this long before exiting was stable: its crash count starts over.
    pub stable_after_secs: u64,
    /// Consecutive fast crashes (each within `stable_after_secs` of its start) after which the
    /// supervisor gives up and the run ends with an error.
    pub max_fast_crashes: u32,
    /// After SIGTERM, how long children get to exit before SIGKILL, in seconds.
    pub stop_grace_secs: u64,
    /// Scheduling niceness (0-19) of the actors the supervisor starts. On a host they share
    /// with the learner and the model trainer, actors that outrun a batch only step with a
    /// policy about to be replaced, so they yield the CPU to the training processes: with 10,
    /// the first MSCV iteration on a 2-core machine comes while pretraining runs at full
    /// speed rather than beside two stepping actors. 0 gives them the learner's priority.
    pub actor_niceness: i32,
    /// Serve Prometheus metrics (`GET /metrics`) here; off when absent. With `--actors` the
    /// children serve on the next ports (replay +1, model trainer +2, actor i +3+i), or each on
    /// a free port when the port is 0 (every process logs where).
    pub metrics_listen: Option<std::net::SocketAddr>,
    /// Serve the state-changing rpcs (PublishPolicy, Insert, PublishModel, RollBack) without a
    /// token on a `host` beyond loopback; refused otherwise.
    pub allow_open: bool,
}

impl ClusterConfig {
    /// Where the `index`-th process after the learner serves its metrics, if the learner does.
    pub fn child_metrics(&self, index: u16) -> Option<std::net::SocketAddr> {
        self.metrics_listen.map(|a| match a.port() {
            0 => a,
            p => std::net::SocketAddr::new(a.ip(), p.saturating_add(index)),
        })
    }
}

impl Default for ClusterConfig {
    fn default() -> Self {
        ClusterConfig {
            host: IpAddr::V4(Ipv4Addr::LOCALHOST),
            learner_port: 50051,
            replay_port: 50052,
            model_port: 50053,
            replay_addr: None,
            model_addr: None,
            token: None,
            access: Default::default(),
            actors: 0,
            run_name: None,
            min_model_updates: None,
            batch_poll_ms: 2000,
            stall_timeout_secs: 0,
            retain_versions: 8,
            act_concurrency: 0,
            act_queue: 0,
            progress_timeout_secs: 600,
            restart_backoff_ms: 500,
            stable_after_secs: 30,
            max_fast_crashes: 5,
            stop_grace_secs: 10,
            actor_niceness: 10,
            metrics_listen: None,
            allow_open: false,
        }
    }
}

impl ClusterConfig {
    /// The host clients dial for a service listening on `host`: loopback for an unspecified
    /// (`0.0.0.0`, `::`) listen host.
    pub fn connect_host(&self) -> IpAddr {
        if self.host.is_unspecified() {
            IpAddr::V4(Ipv4Addr::LOCALHOST)
        } else {
            self.host
        }
    }

    /// `host:port` for dialing a service of this run on `port`.
    pub fn local_addr(&self, port: u16) -> String {
        std::net::SocketAddr::new(self.connect_host(), port).to_string()
    }

    /// Where the learner reaches replay.
    pub fn replay_addr(&self) -> String {
        self.replay_addr
            .clone()
            .unwrap_or_else(|| self.local_addr(self.replay_port))
    }

    /// Where the learner reaches the model trainer.
    pub fn model_addr(&self) -> String {
        self.model_addr
            .clone()
            .unwrap_or_else(|| self.local_addr(self.model_port))
    }

    /// The credentials the config names, read and checked.
    pub fn credentials(&self) -> Result<mscv_proto::server::Credentials, mscv_proto::Error> {
        self.access.load(self.token.as_deref())
    }

    /// Who may call the learner's PolicyService: the learner's own credential publishes; the
    /// reads are open unless a read token is given.
    pub fn auth(&self) -> Result<mscv_proto::Auth, mscv_proto::Error> {
        use mscv_proto::server::Role;
        self.credentials()?
            .server_auth(Some(Role::Learner), &[Role::Learner])
    }

    fn validate(&self) -> Result<(), ConfigError> {
        for (field, set) in [
            (
                "learner_token_file",
                self.access.learner_token_file.is_some(),
            ),
            (
                "trainer_token_file",
                self.access.trainer_token_file.is_some(),
            ),
        ] {
            if set {
                return Err(invalid(
                    "cluster.access",
                    format!(
                        "{field} is a server's list of whom it accepts: the learner's own token \
                         is token_file"
                    ),
                ));
            }
        }
        if self.access.actor_tokens_file.is_some() && self.actors == 0 {
            return Err(invalid(
                "cluster.access.actor_tokens_file",
                "is handed to the replay that `actors` starts: give it to your replay instead",
            ));
        }
        if let Some(t) = &self.token {
            mscv_proto::BearerToken::new(Some(t))
                .map_err(|e| invalid("cluster.token", e.to_string()))?;
        }
        let auth = self
            .auth()
            .map_err(|e| invalid("cluster.access", e.to_string()))?;
        // with actors the supervisor makes a credential per role when none is given
        let protected = auth.is_enabled() || self.actors > 0;
        mscv_proto::server::check_exposure(self.host, protected, self.allow_open)
            .map_err(|why| invalid("cluster.host", why))?;
        if let Some(name) = &self.run_name {
            mscv_replay::shm::ChannelConfig::new(name.clone())
                .validate()
                .map_err(|e| invalid("cluster.run_name", e.to_string()))?;
        }
        let ports = [self.learner_port, self.replay_port, self.model_port];
        for (i, p) in ports.iter().enumerate() {
            if *p != 0 && ports[..i].contains(p) {
                return Err(invalid(
                    "cluster",
                    format!("port {p} is given to two services"),
                ));
            }
        }
        for (field, addr) in [
            ("cluster.replay_addr", &self.replay_addr),
            ("cluster.model_addr", &self.model_addr),
        ] {
            if let Some(a) = addr
                && a.trim().is_empty()
            {
                return Err(invalid(field, "must be an address (or absent)"));
            }
        }
        for (field, v) in [
            ("cluster.batch_poll_ms", self.batch_poll_ms),
            ("cluster.retain_versions", self.retain_versions as u64),
            ("cluster.restart_backoff_ms", self.restart_backoff_ms),
            ("cluster.max_fast_crashes", u64::from(self.max_fast_crashes)),
        ] {
            if v == 0 {
                return Err(invalid(field, "must be positive"));
            }
        }
        if self.batch_poll_ms > u64::from(u32::MAX) {
            return Err(invalid("cluster.batch_poll_ms", "too large"));
        }
        if !(0..=19).contains(&self.actor_niceness) {
            return Err(invalid("cluster.actor_niceness", "must be 0 to 19"));
        }
        Ok(())
    }
}

/// A training run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    /// Gymnasium id of the task, e.g. "Hopper-v5".
    pub env: String,
    pub algo: AlgoKind,
    /// Seeds everything: networks, environments, noise, sampling.
    pub seed: u64,
    /// Policy updates to run.
    pub iterations: usize,
    /// Steps per on-policy batch (paper: 5000; Walker 25000).
    pub batch_steps: usize,
    /// Stop early once the batch's mean episode return reaches this.
    pub target_return: Option<f64>,
    /// With `target_return` and evaluations on: stop only once a deterministic-policy
    /// evaluation has reached `target_return` too (each at its own iteration), so that a run
    /// records both iterations to threshold.
    pub target_needs_eval: bool,
    /// Where metrics, plots and checkpoints go; default `runs/<env>-<algo>-s<seed>`.
    pub run_dir: Option<PathBuf>,
    /// Checkpoint every this many iterations (and at the end); 0 = only at the end.
    pub checkpoint_every: usize,
    /// Evaluate the deterministic policy every this many iterations; 0 = never.
    pub eval_every: usize,
    pub eval_episodes: usize,
    pub collect: CollectConfig,
    pub model_trainer: ModelTrainerConfig,
    /// Every hyperparameter of the algorithm (networks, MSCV, TRPO, model, value).
    pub algorithm: AlgoConfig,
    /// The distributed wiring (ignored in process).
    pub cluster: ClusterConfig,
}

impl TrainConfig {
    /// Whether the run is done early: `batch_reached` and `eval_reached` say whether the
    /// batch's mean return and the evaluation have reached `target_return` yet.
    pub fn target_reached(&self, batch_reached: bool, eval_reached: bool) -> bool {
        self.target_return.is_some()
            && batch_reached
            && (eval_reached || !self.target_needs_eval || self.eval_every == 0)
    }
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            env: "Hopper-v5".into(),
            algo: AlgoKind::Mscv,
            seed: 0,
            iterations: 100,
            batch_steps: 5000,
            target_return: None,
            target_needs_eval: false,
            run_dir: None,
            checkpoint_every: 10,
            eval_every: 10,
            eval_episodes: 5,
            collect: CollectConfig::default(),
            model_trainer: ModelTrainerConfig::default(),
            algorithm: AlgoConfig::default(),
            cluster: ClusterConfig::default(),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error(transparent)]
    File(#[from] mscv_runtime::config_file::ConfigFileError),
    #[error("bad config: {field}: {reason}")]
    Invalid { field: String, reason: String },
}

fn invalid(field: &str, reason: impl Into<String>) -> ConfigError {
    ConfigError::Invalid {
        field: field.into(),
        reason: reason.into(),
    }
}

/// `algorithm.mscv.preset` becomes the fields it stands for (the fields given beside it win).
fn expand_presets(table: &mut toml::Table) {
    if let Some(toml::Value::Table(a)) = table.get_mut("algorithm") {
        mscv_algo::config::expand_algorithm_presets(a);
    }
}

impl TrainConfig {
    /// Reads a TOML file; unknown keys are errors that name the key.
    pub fn from_toml_file(path: &Path) -> Result<Self, ConfigError> {
        let mut table = mscv_runtime::config_file::read_table(path)?;
        expand_presets(&mut table);
        Ok(mscv_runtime::config_file::from_table(path, table)?)
    }

    /// Parses TOML, expanding `algorithm.mscv.preset` first (the fields given beside it win).
    pub fn from_toml_str(text: &str) -> Result<Self, String> {
        let mut table: toml::Table = text.parse().map_err(|e: toml::de::Error| e.to_string())?;
        expand_presets(&mut table);
        table.try_into().map_err(|e: toml::de::Error| e.to_string())
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        self.env
            .parse::<mscv_envs::EnvId>()
            .map_err(|e| invalid("env", e.to_string()))?;
        if self.batch_steps == 0 {
            return Err(invalid("batch_steps", "must be positive"));
        }
        if self.collect.num_envs == 0 || self.collect.threads == 0 {
            return Err(invalid("collect", "num_envs and threads must be positive"));
        }
        if self.collect.segment_len == 0 {
            return Err(invalid("collect.segment_len", "must be positive"));
        }
        self.model_trainer.validate()?;
        if self.eval_every > 0 && self.eval_episodes == 0 {
            return Err(invalid(
                "eval_episodes",
                "must be positive when eval_every > 0",
            ));
        }
        if let Some(t) = self.target_return
            && !t.is_finite()
        {
            return Err(invalid("target_return", "must be finite"));
        }
        self.algorithm
            .validate()
            .map_err(|e| invalid("algorithm", e.to_string()))?;
        self.cluster.validate()?;
        Ok(())
    }

    /// Model-trainer updates per batch the distributed learner waits for.
    pub fn min_model_updates(&self) -> u64 {
        self.cluster
            .min_model_updates
            .unwrap_or(self.model_trainer.model_updates(self.batch_steps) as u64)
    }

    pub fn run_dir(&self) -> PathBuf {
        self.run_dir.clone().unwrap_or_else(|| {
            PathBuf::from("runs").join(format!("{}-{}-s{}", self.env, self.algo.name(), self.seed))
        })
    }
}

/// With `episode_end = "continuation"` and no bounds given, the task's own termination rule
/// (`EnvId::healthy_bounds`), each edge smoothed over a tenth of its bound's distance from the
/// initial pose: sharp enough that c(s') is ~1 wherever healthy episodes spend their time, wide
/// enough that an imagined step toward a fall feels it. Bounds given in the config are kept.
pub fn fill_task_continuation(a: &mut AlgoConfig, env: EnvId) {
    let c = &mut a.mscv.continuation;
    if a.mscv.episode_end != EpisodeEnd::Continuation || !c.bounds.is_empty() {
        return;
    }
    c.bounds = env
        .healthy_bounds()
        .into_iter()
        .map(|b| HealthyBound {
            index: b.index,
            lo: b.lo,
            hi: b.hi,
            width: 0.1 * b.margin(),
        })
        .collect();
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_the_papers_and_validate() {
        let c = TrainConfig::default();
        c.validate().unwrap();
        assert_eq!(c.batch_steps, 5000);
        assert_eq!(c.algorithm.gamma, 0.995);
        assert_eq!(c.algorithm.mscv.k_max, 2);
        assert_eq!(c.algorithm.model.alpha, 10.0);
    }

    #[test]
    fn unknown_keys_are_errors_naming_the_key() {
        let err = toml::from_str::<TrainConfig>("batch_stepz = 3").unwrap_err();
        assert!(err.to_string().contains("batch_stepz"), "{err}");
        let err = toml::from_str::<TrainConfig>("[algorithm.trpo]\nmax_kll = 0.1").unwrap_err();
        assert!(err.to_string().contains("max_kll"), "{err}");
    }

    #[test]
    fn the_cluster_section_parses_validates_and_never_serializes_the_token() {
        let c: TrainConfig = toml::from_str(
            "[cluster]\nhost = \"0.0.0.0\"\nactors = 2\ntoken = \"s3cret\"\nreplay_port = 0\n",
        )
        .unwrap();
        c.validate().unwrap();
        assert_eq!(c.cluster.actors, 2);
        assert_eq!(c.cluster.replay_addr(), "127.0.0.1:0");
        assert_eq!(c.cluster.model_addr(), "127.0.0.1:50053");
        let text = toml::to_string(&c).unwrap();
        assert!(!text.contains("s3cret"), "{text}");
        assert!(!serde_json::to_string(&c).unwrap().contains("s3cret"));
        assert_eq!(c.min_model_updates(), 50);

        for (bad, field) in [
            ("[cluster]\ntoken = \"a b\"", "cluster.token"),
            ("[cluster]\nrun_name = \"a/b\"", "cluster.run_name"),
            ("[cluster]\nreplay_port = 50051", "cluster"),
            ("[cluster]\nbatch_poll_ms = 0", "cluster.batch_poll_ms"),
        ] {
            let c: TrainConfig = toml::from_str(bad).unwrap();
            let e = c.validate().unwrap_err().to_string();
            assert!(e.contains(field), "{bad}: {e}");
        }
        assert!(toml::from_str::<TrainConfig>("[cluster]\nactor = 2").is_err());
    }

    #[test]
    fn the_model_and_value_budget_follows_the_data_and_the_old_names_say_what_replaced_them() {
        let mut c = TrainConfig::default();
        let m = &c.model_trainer;
        // Hopper's 5000-step batch; Walker2d's 25,000 five times as much
        assert_eq!((m.model_updates(5000), m.value_updates(5000)), (50, 2000));
        assert_eq!(
            (m.model_updates(25_000), m.value_updates(25_000)),
            (250, 10_000)
        );
        assert_eq!(m.replay_capacity_steps(5000), 200_000);
        assert_eq!(m.replay_capacity_steps(25_000), 1_000_000);
        assert_eq!(m.value_steps_per_model_step(), 40);
        c.batch_steps = 25_000;
        assert_eq!(c.min_model_updates(), 250);
        // a small batch still trains
        assert_eq!((m.model_updates(8), m.value_updates(8)), (1, 3));

        let mut m = ModelTrainerConfig {
            model_updates_per_1k_steps: 0.0,
            ..Default::default()
        };
        assert_eq!(
            (m.model_updates(5000), m.value_steps_per_model_step()),
            (0, 400)
        );
        m.model_updates_per_1k_steps = 30.0;
        m.value_updates_per_1k_steps = 100.0;
        assert_eq!(m.value_steps_per_model_step(), 4, "rounded up");

        for (bad, field, names) in [
            (
                "[model_trainer]\nmodel_updates_per_batch = 100",
                "model_trainer.model_updates_per_batch",
                "model_updates_per_1k_steps",
            ),
            (
                "[model_trainer]\nvalue_updates_per_batch = 2000",
                "model_trainer.value_updates_per_batch",
                "value_updates_per_1k_steps",
            ),
            (
                "[model_trainer]\nreplay_capacity = 200000",
                "model_trainer.replay_capacity",
                "replay_capacity_batches",
            ),
            (
                "[model_trainer]\nmodel_updates_per_1k_steps = -1.0",
                "model_trainer.model_updates_per_1k_steps",
                ">= 0",
            ),
            (
                "[model_trainer]\nreplay_capacity_batches = 0",
                "model_trainer.replay_capacity_batches",
                "one batch",
            ),
        ] {
            let c: TrainConfig = toml::from_str(bad).unwrap();
            let e = c.validate().unwrap_err().to_string();
            assert!(e.contains(field) && e.contains(names), "{bad}: {e}");
        }
        let text = toml::to_string(&TrainConfig::default()).unwrap();
        assert!(
            !text.contains("per_batch"),
            "the old names are never written: {text}"
        );
    }

    #[test]
    fn invalid_values_name_the_field() {
        let c: TrainConfig = toml::from_str("env = \"Hopper-v9\"").unwrap();
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("env") && e.contains("Hopper-v5"), "{e}");
        let c: TrainConfig = toml::from_str("[algorithm]\ngamma = 1.5").unwrap();
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("gamma"), "{e}");
    }

    #[test]
    fn a_continuation_gets_the_tasks_healthy_bounds_unless_the_config_gives_its_own() {
        use mscv_algo::config::{EpisodeEnd, HealthyBound};
        let mut a = AlgoConfig::default();
        a.mscv.episode_end = EpisodeEnd::Imagine;
        fill_task_continuation(&mut a, EnvId::Hopper);
        assert!(
            a.mscv.continuation.bounds.is_empty(),
            "only for continuation"
        );
        // the default
        a.mscv.episode_end = EpisodeEnd::Continuation;
        assert_eq!(AlgoConfig::default().mscv.episode_end, a.mscv.episode_end);
        fill_task_continuation(&mut a, EnvId::Hopper);
        let b = &a.mscv.continuation.bounds;
        // height above 0.7 (1.25 at reset), angle within +-0.2 (0 at reset)
        assert_eq!(b.len(), 2, "{b:?}");
        assert_eq!((b[0].index, b[0].lo, b[0].hi), (0, Some(0.7), None));
        assert!((b[0].width - 0.055).abs() < 1e-12 && (b[1].width - 0.02).abs() < 1e-12);
        a.validate().unwrap();
        let mut s = AlgoConfig::default();
        s.mscv.episode_end = EpisodeEnd::Continuation;
        fill_task_continuation(&mut s, EnvId::Swimmer);
        assert!(
            s.mscv.continuation.bounds.is_empty(),
            "Swimmer never terminates"
        );
        let own = vec![HealthyBound {
            index: 3,
            lo: Some(-1.0),
            hi: None,
            width: 0.5,
        }];
        let mut w = AlgoConfig::default();
        w.mscv.episode_end = EpisodeEnd::Continuation;
        w.mscv.continuation.bounds = own.clone();
        fill_task_continuation(&mut w, EnvId::Walker2d);
        assert_eq!(w.mscv.continuation.bounds, own);
    }
}
