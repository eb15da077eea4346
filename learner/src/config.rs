//! The training run's configuration: one struct, defaults in code (the paper's settings), loadable
//! from a TOML file, overridable by flags, validated once at start and logged resolved.

use std::path::{Path, PathBuf};

use mscv_algo::AlgoConfig;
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
}

impl Default for CollectConfig {
    fn default() -> Self {
        CollectConfig {
            num_envs: 8,
            threads: 2,
            segment_len: 500,
        }
    }
}

/// How much the dynamics model and the value function train per collected batch
/// (Algorithm 1's inner "for n iterations" loop) and how much replay holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ModelTrainerConfig {
    /// Model gradient steps per collected batch (the paper's n; it gives no number).
    pub model_updates_per_batch: usize,
    /// Off-policy value gradient steps per collected batch.
    pub value_updates_per_batch: usize,
    /// Replay capacity in steps (FIFO): the off-policy data the model and value see.
    pub replay_capacity: usize,
    /// Segments older than this many policy versions are refused by replay.
    pub max_staleness: u64,
}

impl Default for ModelTrainerConfig {
    fn default() -> Self {
        ModelTrainerConfig {
            model_updates_per_batch: 100,
            value_updates_per_batch: 100,
            replay_capacity: 200_000,
            max_staleness: 10,
        }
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
            run_dir: None,
            checkpoint_every: 10,
            eval_every: 10,
            eval_episodes: 5,
            collect: CollectConfig::default(),
            model_trainer: ModelTrainerConfig::default(),
            algorithm: AlgoConfig::default(),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read config file {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("bad config file {path}: {message}")]
    Parse { path: PathBuf, message: String },
    #[error("bad config: {field}: {reason}")]
    Invalid { field: String, reason: String },
}

fn invalid(field: &str, reason: impl Into<String>) -> ConfigError {
    ConfigError::Invalid {
        field: field.into(),
        reason: reason.into(),
    }
}

impl TrainConfig {
    /// Reads a TOML file; unknown keys are errors that name the key.
    pub fn from_toml_file(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.into(),
            source,
        })?;
        toml::from_str(&text).map_err(|e| ConfigError::Parse {
            path: path.into(),
            message: e.to_string(),
        })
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
        if self.model_trainer.replay_capacity < self.batch_steps {
            return Err(invalid(
                "model_trainer.replay_capacity",
                format!("must hold at least one batch ({} steps)", self.batch_steps),
            ));
        }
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
        Ok(())
    }

    pub fn run_dir(&self) -> PathBuf {
        self.run_dir.clone().unwrap_or_else(|| {
            PathBuf::from("runs").join(format!("{}-{}-s{}", self.env, self.algo.name(), self.seed))
        })
    }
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
    fn invalid_values_name_the_field() {
        let c: TrainConfig = toml::from_str("env = \"Hopper-v9\"").unwrap();
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("env") && e.contains("Hopper-v5"), "{e}");
        let c: TrainConfig = toml::from_str("[algorithm]\ngamma = 1.5").unwrap();
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("gamma"), "{e}");
    }
}
