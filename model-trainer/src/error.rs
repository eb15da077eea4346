//! The crate's one error type. Conditions that only delay work (replay not ready, learner not
//! reachable yet) never become errors: the tasks that meet them back off and retry. What is left
//! here stops the process, or is answered to a gRPC caller through [`mscv_proto::to_status`].

use std::path::PathBuf;

use mscv_algo::AlgoError;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The config file cannot be read, or is not valid TOML for [`crate::Config`] (the
    /// message names the key).
    #[error(transparent)]
    ConfigFile(#[from] mscv_runtime::config_file::ConfigFileError),
    /// A config value is out of range; `field` is its dotted path.
    #[error("bad config: {field}: {reason}")]
    Config { field: String, reason: String },
    /// Data from another process (policy, replay) or a checkpoint does not have the dimensions
    /// this trainer was configured with; retrying cannot fix it.
    #[error("{what} has obs_dim {got_obs}, act_dim {got_act}; expected {obs_dim}, {act_dim}")]
    DimMismatch {
        what: &'static str,
        got_obs: usize,
        got_act: usize,
        obs_dim: usize,
        act_dim: usize,
    },
    /// The learner serves a policy of another task.
    #[error("learner serves {got:?}, configured for {expected:?}")]
    EnvMismatch { got: String, expected: String },
    /// A checkpoint file exists but cannot be resumed from.
    #[error("checkpoint {path}: {reason}")]
    Checkpoint { path: PathBuf, reason: String },
    #[error("io {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    /// A training step failed for a reason other than a refused non-finite update.
    #[error("algorithm: {0}")]
    Algo(#[from] AlgoError),
    #[error(transparent)]
    Proto(#[from] mscv_proto::Error),
    /// A task or the training thread ended without reporting: it panicked.
    #[error("{what} panicked")]
    Panicked { what: &'static str },
}

impl Error {
    pub(crate) fn config(field: impl Into<String>, reason: impl Into<String>) -> Self {
        Error::Config {
            field: field.into(),
            reason: reason.into(),
        }
    }

    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            source,
        }
    }
}
