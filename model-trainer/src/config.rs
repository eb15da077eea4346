//! The model trainer's configuration: one struct, defaults in code, loadable from a TOML file,
//! overridable by flags ([`Args`]), validated once at start and logged resolved.
//!
//! The top-level `env`, `seed` and `batch_steps` keys and the `[algorithm]` table have the learner's names and
//! shape; `--learner-config FILE` reads exactly those from the learner's own file (ignoring its
//! other keys), so one file configures both processes. Precedence: defaults, then the learner's
//! file, then `--config`, then flags.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use mscv_algo::{AlgoConfig, AlgoError};
use mscv_runtime::config_file;
use serde::{Deserialize, Serialize};

use crate::error::Error;

/// Where the model trainer serves `ModelService` by default (the learner is on 50051, replay on
/// 50052).
pub const DEFAULT_LISTEN: &str = "127.0.0.1:50053";

/// Everything the model trainer process is told.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// Where `ModelService` listens. `main` binds it; [`crate::run`] takes the bound listener.
    pub listen: SocketAddr,
    /// The learner's `PolicyService`, `host:port` or an `http://` URI.
    pub learner: String,
    /// The replay's `ReplayService`.
    pub replay: String,
    /// This process's own token inline: the model trainer's credential, sent on its calls
    /// to replay (sampling) and accepted by `PublishModel`. Alone (no role files in
    /// `[access]`) it is the single token of earlier versions, accepted for every rpc. Never
    /// logged; prefer `access.token_file` (`--token-file`), since `ps` shows a flag.
    #[serde(skip_serializing)]
    pub token: Option<String>,
    /// Credential files (`[access]`): `token_file` (the trainer's own token), and what this
    /// server accepts: `learner_token_file` (RollBack), `trainer_token_file` (PublishModel, its
    /// own token when absent), `read_token_file` (closes WatchModel and GetModel).
    pub access: mscv_proto::server::AccessConfig,
    /// Gymnasium id of the task, e.g. "Hopper-v5": gives the dimensions unless `obs_dim` and
    /// `act_dim` are set, and must match the `env_id` of the learner's policies.
    pub env: String,
    /// Observation size, overriding the one `env` implies (set both or neither).
    pub obs_dim: Option<usize>,
    /// Action size, overriding the one `env` implies.
    pub act_dim: Option<usize>,
    /// Seeds network initialisation and every sampling request.
    pub seed: u64,
    /// Fit the off-policy value function (ALGORITHM.md, "Value function"). MSCV needs it; with
    /// `false` only the model is trained and snapshots carry empty `value` bytes.
    pub train_value: bool,
    /// Value steps per model update, each on its own minibatch of `algorithm.value.minibatch`
    /// transitions (one sampling call brings all of them). TD(0) against a Polyak target needs
    /// far more steps than the model: `learner --actors N` sets this to the learner's
    /// `[model_trainer] value_updates_per_1k_steps / model_updates_per_1k_steps` (400 / 10), the
    /// split its in-process trainer uses, so that both wirings fit V equally hard
    /// (results/issue3 shows what too few steps cost).
    pub value_steps_per_model_step: u32,
    /// The update gate: updates needed after batch v is in replay before a snapshot counts as
    /// trained for batch v. A snapshot is published the moment the gate opens. The learner's
    /// `cluster.min_model_updates` (by default its `model_updates_per_1k_steps` for one batch),
    /// which `learner --actors N` passes on.
    pub min_model_updates: u64,
    /// The budget follows the need: the gate opens before `min_model_updates` once the model
    /// stops improving on held-out windows of the batch (`[until_converged]`, the learner's
    /// `[model_trainer.until_converged]`; see `mscv_replay::Convergence`). Absent: a fixed
    /// budget.
    pub until_converged: Option<mscv_replay::Convergence>,
    /// Steps of one learner batch (the learner's `batch_steps`, read from `--learner-config`
    /// when given). Batch v is in replay once replay holds this many steps of policy v; the gate
    /// counts batch v's updates from then, on data sampled after it (Algorithm 1's order).
    pub batch_steps: u64,
    /// Publish a snapshot at least every this many updates (once pretraining is done).
    pub publish_every: u64,
    /// Steps replay must hold before training starts.
    pub min_replay_steps: u64,
    /// Sampled batches kept ready per kind (windows, transitions), so the training thread
    /// rarely waits on the network.
    pub prefetch: usize,
    /// Published snapshots kept for `GetModel` by version.
    pub retain_snapshots: usize,
    /// Where checkpoints go, and are resumed from when present. `None`: no checkpoints.
    pub checkpoint_dir: Option<PathBuf>,
    /// Checkpoint every this many updates (and always after pretraining, after each batch's
    /// gate-open snapshot, and at shutdown); 0: only at those.
    pub checkpoint_every: u64,
    /// Seconds between progress logs.
    pub log_every_secs: f64,
    /// Serve `PublishModel` and `RollBack` without a token on an address beyond loopback
    /// (refused otherwise).
    pub allow_open: bool,
    /// Names this file used to have, refused by [`Config::validate`] with the name that
    /// replaced each (the learner's names for the same numbers).
    #[serde(default, skip_serializing)]
    pub value_steps_per_update: Option<toml::Value>,
    #[serde(default, skip_serializing)]
    pub min_updates_per_batch: Option<toml::Value>,
    /// The algorithm's hyperparameters, the learner's `[algorithm]` table. Read here: `gamma`,
    /// `model` (networks, K = `window`, `minibatch`, Adam, `pretrain_steps`) and `value`
    /// (network, `minibatch`, Adam, `w_max`, `polyak`).
    pub algorithm: AlgoConfig,
}

impl Default for Config {
    fn default() -> Self {
        Config {
            listen: DEFAULT_LISTEN.parse().expect("the default address parses"),
            learner: "127.0.0.1:50051".into(),
            replay: "127.0.0.1:50052".into(),
            token: None,
            access: Default::default(),
            env: "Hopper-v5".into(),
            obs_dim: None,
            act_dim: None,
            seed: 0,
            train_value: true,
            value_steps_per_model_step: 40,
            min_model_updates: 50,
            until_converged: None,
            batch_steps: 5000,
            publish_every: 50,
            // one on-policy batch of the paper (section 6): pretraining sees a full batch of
            // the initial policy
            min_replay_steps: 5000,
            prefetch: 4,
            retain_snapshots: 8,
            checkpoint_dir: None,
            checkpoint_every: 1000,
            log_every_secs: 10.0,
            allow_open: false,
            value_steps_per_update: None,
            min_updates_per_batch: None,
            algorithm: AlgoConfig::default(),
        }
    }
}

/// Observation and action sizes of the v5 tasks with their default options. The same table as
/// `mscv_envs::EnvId::{obs_dim, act_dim}` (a test checks), kept here so that the model trainer
/// does not link MuJoCo.
const ENV_DIMS: &[(&str, usize, usize)] = &[
    ("Hopper-v5", 11, 3),
    ("Walker2d-v5", 17, 6),
    ("Swimmer-v5", 8, 2),
    ("Reacher-v5", 10, 2),
    ("HalfCheetah-v5", 17, 6),
    ("Ant-v5", 105, 8),
];

/// `(obs_dim, act_dim)` of a known task.
pub fn env_dims(env: &str) -> Option<(usize, usize)> {
    ENV_DIMS
        .iter()
        .find(|(id, _, _)| *id == env)
        .map(|&(_, n, m)| (n, m))
}

/// The keys of the learner's config file that mean the same here.
const SHARED_KEYS: &[&str] = &["env", "seed", "batch_steps", "algorithm"];

fn algo_field(e: AlgoError) -> Error {
    match e {
        AlgoError::InvalidConfig { field, reason } => {
            Error::config(format!("algorithm.{field}"), reason)
        }
        other => Error::config("algorithm", other.to_string()),
    }
}

impl Config {
    /// Reads a TOML file; a missing key takes its default, an unknown or mistyped key is an
    /// error that names it.
    pub fn from_toml_file(path: &Path) -> Result<Self, Error> {
        Self::from_files(None, Some(path))
    }

    /// The config from the keys the learner's file shares with this one (`env`, `seed`,
    /// `[algorithm]`; the learner's other keys are ignored), then this process's own file over
    /// them (tables merge key by key), then the defaults for whatever neither sets.
    pub fn from_files(learner: Option<&Path>, own: Option<&Path>) -> Result<Self, Error> {
        let mut merged = toml::Table::new();
        if let Some(path) = learner {
            let mut table = config_file::read_table(path)?;
            let shared: toml::Table = SHARED_KEYS
                .iter()
                .filter_map(|&k| table.remove(k).map(|v| (k.to_string(), v)))
                .collect();
            // checked on their own first, so that an error names the file it is in
            config_file::from_table::<Config>(path, shared.clone())?;
            merged = shared;
        }
        if let Some(path) = own {
            // typed as a whole first: the error then shows the line and the key
            let alone: Config = config_file::read(path)?;
            if learner.is_none() {
                return Ok(alone);
            }
            config_file::merge_tables(&mut merged, config_file::read_table(path)?);
        }
        let path = own.or(learner).unwrap_or(Path::new("defaults"));
        Ok(config_file::from_table(path, merged)?)
    }

    /// `(obs_dim, act_dim)`: the explicit pair, or the one `env` implies.
    pub fn dims(&self) -> Result<(usize, usize), Error> {
        match (self.obs_dim, self.act_dim) {
            (Some(n), Some(m)) => Ok((n, m)),
            (None, None) => env_dims(&self.env).ok_or_else(|| {
                let known: Vec<&str> = ENV_DIMS.iter().map(|e| e.0).collect();
                Error::config(
                    "env",
                    format!(
                        "unknown task {:?} (known: {}); set obs_dim and act_dim for others",
                        self.env,
                        known.join(", ")
                    ),
                )
            }),
            _ => Err(Error::config(
                if self.obs_dim.is_none() {
                    "obs_dim"
                } else {
                    "act_dim"
                },
                "set both obs_dim and act_dim, or neither",
            )),
        }
    }

    /// Checks every field once, naming the first bad one.
    pub fn validate(&self) -> Result<(), Error> {
        for (old, value, new) in [
            (
                "value_steps_per_update",
                &self.value_steps_per_update,
                "value_steps_per_model_step",
            ),
            (
                "min_updates_per_batch",
                &self.min_updates_per_batch,
                "min_model_updates",
            ),
        ] {
            if value.is_some() {
                return Err(Error::config(
                    old,
                    format!("was renamed: use {new} (the learner's name for the same number)"),
                ));
            }
        }
        if let Some(c) = &self.until_converged {
            c.validate()
                .map_err(|(field, why)| Error::config(field, why))?;
        }
        if let Some(t) = &self.token {
            mscv_proto::BearerToken::new(Some(t))
                .map_err(|e| Error::config("token", e.to_string()))?;
        }
        let auth = self.auth()?;
        mscv_proto::server::check_exposure(self.listen.ip(), auth.is_enabled(), self.allow_open)
            .map_err(|why| Error::config("listen", why))?;
        let (n, m) = self.dims()?;
        if n == 0 || m == 0 {
            return Err(Error::config("obs_dim", "dimensions must be positive"));
        }
        for (field, addr) in [("learner", &self.learner), ("replay", &self.replay)] {
            if addr.trim().is_empty() {
                return Err(Error::config(field, "must be an address"));
            }
        }
        let positive = [
            ("publish_every", self.publish_every),
            ("batch_steps", self.batch_steps),
            ("prefetch", self.prefetch as u64),
            (
                "value_steps_per_model_step",
                self.value_steps_per_model_step as u64,
            ),
            ("retain_snapshots", self.retain_snapshots as u64),
        ];
        for (field, value) in positive {
            if value == 0 {
                return Err(Error::config(field, "must be positive"));
            }
        }
        if !(self.log_every_secs.is_finite() && self.log_every_secs > 0.0) {
            return Err(Error::config("log_every_secs", "must be positive"));
        }
        let model = &self.algorithm.model;
        let value = &self.algorithm.value;
        // sizes travel as u32 in the sampling requests
        for (field, v) in [
            ("algorithm.model.window", model.window),
            ("algorithm.model.minibatch", model.minibatch),
            ("algorithm.value.minibatch", value.minibatch),
            (
                "value_steps_per_model_step",
                value.minibatch * self.value_steps_per_model_step as usize,
            ),
        ] {
            if v > u32::MAX as usize {
                return Err(Error::config(field, "too large"));
            }
        }
        self.algorithm.validate().map_err(algo_field)
    }

    /// The credentials the config names, read and checked.
    pub fn credentials(&self) -> Result<mscv_proto::server::Credentials, Error> {
        Ok(self.access.load(self.token.as_deref())?)
    }

    /// Who may call what: the model trainer's own role publishes models; the learner rolls
    /// it back.
    pub fn auth(&self) -> Result<mscv_proto::Auth, Error> {
        use mscv_proto::server::Role;
        Ok(self
            .credentials()?
            .server_auth(Some(Role::Trainer), &[Role::Trainer, Role::Learner])?)
    }

    /// The config as logged: everything but the token, which shows only as set or not.
    pub fn to_log_string(&self) -> String {
        serde_json::to_string(self).unwrap_or_else(|e| format!("unprintable config: {e}"))
    }
}

/// The command line. Every flag overrides the matching key of the `--config` file.
#[derive(Debug, Default, Clone, clap::Parser)]
#[command(
    name = "model-trainer",
    about = "Fits the dynamics model and the off-policy value function from replay and serves their snapshots."
)]
pub struct Args {
    /// TOML file with any of the config keys (see `Config`).
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// The learner's TOML file: its `env`, `seed`, `batch_steps` and `[algorithm]` table are used, its other
    /// keys ignored. `--config` and flags override it.
    #[arg(long, value_name = "FILE")]
    pub learner_config: Option<PathBuf>,
    /// Address to serve ModelService on.
    #[arg(long)]
    pub listen: Option<SocketAddr>,
    /// Serve on the listening socket inherited as this file descriptor instead of binding
    /// `listen` (how `learner --actors N` starts its children: it binds their ports, so a
    /// restarted child keeps its port and callers wait in the socket's backlog meanwhile).
    #[arg(long, value_name = "FD")]
    pub listen_fd: Option<i32>,
    #[command(flatten)]
    pub log: mscv_runtime::logging::LogArgs,
    #[command(flatten)]
    pub metrics: mscv_runtime::telemetry::MetricsArgs,
    /// The learner's PolicyService address.
    #[arg(long)]
    pub learner: Option<String>,
    /// The replay's ReplayService address.
    #[arg(long)]
    pub replay: Option<String>,
    /// This process's own token inline (`ps` shows it: prefer --token-file).
    #[arg(long, env = "MSCV_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
    #[command(flatten)]
    pub access: mscv_proto::server::AccessArgs,
    /// Serve PublishModel and RollBack without a token on an address beyond loopback
    /// (`allow_open`); without it such a config is refused.
    #[arg(long)]
    pub allow_open: bool,
    /// Gymnasium id of the task, e.g. Hopper-v5.
    #[arg(long)]
    pub env: Option<String>,
    /// Observation size, overriding the one --env implies (with --act-dim).
    #[arg(long)]
    pub obs_dim: Option<usize>,
    /// Action size, overriding the one --env implies (with --obs-dim).
    #[arg(long)]
    pub act_dim: Option<usize>,
    /// Seeds network initialisation and sampling.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Fit the off-policy value function: true or false.
    #[arg(long, action = clap::ArgAction::Set, value_name = "BOOL")]
    pub train_value: Option<bool>,
    /// Value steps per model update, each on its own minibatch.
    #[arg(long)]
    pub value_steps_per_model_step: Option<u32>,
    /// Updates after batch v is in replay before a snapshot counts as trained for it.
    #[arg(long)]
    pub min_model_updates: Option<u64>,
    /// Steps of one learner batch (the learner's batch_steps).
    #[arg(long)]
    pub batch_steps: Option<u64>,
    /// Publish a snapshot at least every this many updates.
    #[arg(long)]
    pub publish_every: Option<u64>,
    /// Steps replay must hold before training starts.
    #[arg(long)]
    pub min_replay_steps: Option<u64>,
    /// Model pretraining steps (algorithm.model.pretrain_steps).
    #[arg(long)]
    pub pretrain_steps: Option<usize>,
    /// Directory to checkpoint into and resume from.
    #[arg(long)]
    pub checkpoint_dir: Option<PathBuf>,
    /// Checkpoint every this many updates; 0: only at shutdown.
    #[arg(long)]
    pub checkpoint_every: Option<u64>,
    /// Seconds between progress logs.
    #[arg(long)]
    pub log_every_secs: Option<f64>,
}

impl Args {
    /// The file's config (or the defaults) with every given flag applied, validated.
    pub fn resolve(&self) -> Result<Config, Error> {
        let mut c = match (&self.learner_config, &self.config) {
            (None, None) => Config::default(),
            (learner, own) => Config::from_files(learner.as_deref(), own.as_deref())?,
        };
        mscv_runtime::apply_flags!(c, self;
            listen => listen,
            learner => learner,
            replay => replay,
            seed => seed,
            env => env,
            train_value => train_value,
            value_steps_per_model_step => value_steps_per_model_step,
            min_model_updates => min_model_updates,
            batch_steps => batch_steps,
            publish_every => publish_every,
            min_replay_steps => min_replay_steps,
            pretrain_steps => algorithm.model.pretrain_steps,
            checkpoint_every => checkpoint_every,
            log_every_secs => log_every_secs,
            token => token,
            obs_dim => obs_dim,
            act_dim => act_dim,
            checkpoint_dir => checkpoint_dir,
        );
        self.access.apply(&mut c.access);
        c.allow_open |= self.allow_open;
        c.validate()?;
        Ok(c)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_validate_and_use_the_loopback_topology() {
        let c = Config::default();
        c.validate().unwrap();
        assert_eq!(c.listen.to_string(), "127.0.0.1:50053");
        assert_eq!(c.dims().unwrap(), (11, 3));
    }

    #[test]
    fn the_old_schedule_names_are_refused_naming_the_new_ones() {
        for (old, new) in [
            ("value_steps_per_update = 20", "value_steps_per_model_step"),
            ("min_updates_per_batch = 100", "min_model_updates"),
        ] {
            let c: Config = toml::from_str(old).unwrap();
            let e = c.validate().unwrap_err().to_string();
            assert!(e.contains(new), "{old}: {e}");
        }
    }

    #[test]
    fn unknown_and_mistyped_keys_name_the_key() {
        let e = toml::from_str::<Config>("publish_evry = 3")
            .unwrap_err()
            .to_string();
        assert!(e.contains("publish_evry"), "{e}");
        let e = toml::from_str::<Config>("[algorithm.model]\nwindoww = 3")
            .unwrap_err()
            .to_string();
        assert!(e.contains("windoww"), "{e}");
        let e = toml::from_str::<Config>("min_model_updates = \"many\"")
            .unwrap_err()
            .to_string();
        assert!(e.contains("min_model_updates"), "{e}");
    }

    #[test]
    fn the_learners_algorithm_table_parses() {
        let c: Config = toml::from_str(
            "env = \"Walker2d-v5\"\nseed = 3\n[algorithm]\ngamma = 0.99\n[algorithm.model]\nwindow = 2\n",
        )
        .unwrap();
        assert_eq!(c.algorithm.gamma, 0.99);
        assert_eq!(c.algorithm.model.window, 2);
        assert_eq!(c.dims().unwrap(), (17, 6));
    }

    #[test]
    fn invalid_values_name_the_field() {
        let field = |c: Config| match c.validate() {
            Err(Error::Config { field, .. }) => field,
            other => panic!("{other:?}"),
        };
        let mut c = Config::default();
        c.algorithm.model.window = 0;
        assert_eq!(field(c), "algorithm.model.window");
        let c = Config {
            env: "Hopper-v9".into(),
            ..Config::default()
        };
        assert_eq!(field(c), "env");
        let c = Config {
            obs_dim: Some(4),
            ..Config::default()
        };
        assert_eq!(field(c), "act_dim");
        let c = Config {
            publish_every: 0,
            ..Config::default()
        };
        assert_eq!(field(c), "publish_every");
        let c = Config {
            token: Some("a b".into()),
            ..Config::default()
        };
        assert_eq!(field(c), "token");
    }

    #[test]
    fn explicit_dims_override_the_env_table() {
        let c = Config {
            env: "MyTask-v0".into(),
            obs_dim: Some(4),
            act_dim: Some(1),
            ..Config::default()
        };
        c.validate().unwrap();
        assert_eq!(c.dims().unwrap(), (4, 1));
    }

    #[test]
    fn a_written_config_reads_back_the_same_without_its_token() {
        // the learner's supervisor writes this process's config file this way
        let c = Config {
            checkpoint_dir: Some("runs/x/model-trainer".into()),
            token: Some("s3cret".into()),
            ..Config::default()
        };
        let text = toml::to_string_pretty(&c).unwrap();
        assert!(!text.contains("s3cret"));
        let back: Config = toml::from_str(&text).unwrap();
        assert_eq!(back, Config { token: None, ..c });
    }

    #[test]
    fn the_token_is_never_logged() {
        let c = Config {
            token: Some("s3cret".into()),
            ..Config::default()
        };
        assert!(!c.to_log_string().contains("s3cret"));
    }
}
