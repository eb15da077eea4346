//! The error type of the local cluster: the learner's own errors, and what starting and
//! supervising child processes or threads can add.

use std::path::PathBuf;

/// Everything the in-process wiring and the supervisor report, named by what went wrong.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error(transparent)]
    Learner(#[from] mscv_learner::Error),
    #[error("actor: {0}")]
    Actor(#[from] mscv_actor::ActorError),
    #[error("model trainer: {0}")]
    ModelTrainer(#[from] mscv_model_trainer::Error),
    #[error("replay: {0}")]
    Replay(#[from] mscv_replay::ReplayError),
    /// A sibling binary the supervisor needs is not installed next to the learner.
    #[error(
        "`{name}` not found at {}: build every binary of the workspace with `cargo build --release` (or `cargo build` for a debug learner)",
        path.display()
    )]
    MissingBinary { name: &'static str, path: PathBuf },
    #[error("cannot start {name}: {source}")]
    Spawn {
        name: String,
        source: std::io::Error,
    },
    /// A supervised child kept crashing right after it started.
    #[error("{name} crashed {crashes} times in a row, each within {within_secs} s of starting (last: {last}); see {}", log.display())]
    GaveUp {
        name: String,
        crashes: u32,
        within_secs: u64,
        last: String,
        log: PathBuf,
    },
    /// An in-process component's thread ended (it panicked, or reported the error before).
    #[error("the in-process {0} thread ended")]
    ThreadEnded(&'static str),
    /// A component of the in-process wiring failed; the message names it.
    #[error("{0}")]
    InProcess(String),
    #[error("internal: {0}")]
    Internal(String),
}

impl Error {
    /// An io error on `path`, for `map_err` (the learner's kind, which names the path).
    pub(crate) fn io(path: impl Into<PathBuf>) -> impl FnOnce(std::io::Error) -> Error {
        let io = mscv_learner::Error::io(path);
        move |source| Error::Learner(io(source))
    }
}

/// The learner's error conversions, through [`mscv_learner::Error`].
macro_rules! via_learner {
    ($($t:ty),*) => {$(
        impl From<$t> for Error {
            fn from(e: $t) -> Self {
                Error::Learner(e.into())
            }
        }
    )*};
}
via_learner!(
    mscv_proto::Error,
    mscv_learner::config::ConfigError,
    mscv_learner::checkpoint::CheckpointError,
    mscv_algo::AlgoError,
    mscv_envs::EnvError,
    mscv_metrics::MetricsError
);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_missing_binary_names_it_and_the_build_command() {
        let e = Error::MissingBinary {
            name: "replay",
            path: "/x/replay".into(),
        };
        let s = e.to_string();
        assert!(
            s.contains("`replay`") && s.contains("cargo build --release"),
            "{s}"
        );
    }
}
