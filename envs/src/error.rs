//! The crate's one error type.

use std::path::PathBuf;

/// Everything that can go wrong when making, resetting or stepping an environment.
///
/// An error from [`Env::step`](crate::Env::step), [`Env::reset_to_state`](crate::Env::reset_to_state)
/// or [`VecEnv::step`](crate::VecEnv::step) is raised before anything is written: the environment
/// is left exactly as it was and stays usable.
#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    /// The id names no task of the registry.
    #[error("unknown env id '{id}'; known ids: {known}")]
    UnknownId {
        /// The id as given.
        id: String,
        /// The known ids, comma separated.
        known: String,
    },

    /// The model file of the task is not in the assets folder.
    #[error(
        "model file {} not found (set MSCV_ASSETS_DIR, or run scripts/setup.sh to fetch the assets)",
        path.display()
    )]
    ModelNotFound {
        /// The path that was looked for.
        path: PathBuf,
    },

    /// MuJoCo could not load the model file; `message` is MuJoCo's own.
    #[error("could not load model {}: {message}", path.display())]
    ModelLoad {
        /// The model file.
        path: PathBuf,
        /// The loader's message, including MuJoCo's parse error.
        message: String,
    },

    /// The model loaded, but its dimensions are not those of the task.
    #[error("model does not fit {id}: {detail}")]
    ModelMismatch {
        /// The task it was loaded for.
        id: &'static str,
        /// Which dimension differs.
        detail: String,
    },

    /// An action (or a state vector) has the wrong number of elements.
    #[error("{what} has length {got}, expected {expected}")]
    Length {
        /// What was passed: "action", "qpos", "qvel" or "batch of actions".
        what: &'static str,
        /// The length the environment needs.
        expected: usize,
        /// The length passed.
        got: usize,
    },

    /// An action (or a state vector) holds a NaN or an infinity.
    #[error("{what}[{index}] is {value}; values must be finite")]
    NonFinite {
        /// What was passed: "action", "qpos" or "qvel".
        what: &'static str,
        /// The index of the first offending element.
        index: usize,
        /// Its value.
        value: f64,
    },

    /// `step` was called before the first reset or after the episode ended.
    #[error("episode is over or not started; call reset before step")]
    NeedsReset,

    /// An error about one environment of a [`VecEnv`](crate::VecEnv).
    #[error("env {env}: {source}")]
    InEnv {
        /// The environment's index in the batch.
        env: usize,
        /// What went wrong with it.
        source: Box<EnvError>,
    },

    /// The task's next step depends on more than its observation, so it cannot be stepped
    /// from one ([`Env::reset_to_obs`](crate::Env::reset_to_obs)).
    #[error(
        "{id}'s next step depends on more than its observation (its forward reward reads the \
         previous MuJoCo step's body positions), so it cannot be its own model"
    )]
    NotFromObservation {
        /// The task.
        id: &'static str,
    },

    /// A construction option is out of range.
    #[error("invalid option: {0}")]
    InvalidOption(String),

    /// The worker threads of a [`VecEnv`](crate::VecEnv) could not be started.
    #[error("could not start the thread pool: {0}")]
    ThreadPool(String),
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn messages_are_lowercase_and_name_the_values() {
        let err = EnvError::Length {
            what: "action",
            expected: 3,
            got: 2,
        };
        assert_eq!(err.to_string(), "action has length 2, expected 3");
        let err = EnvError::InEnv {
            env: 4,
            source: Box::new(EnvError::NonFinite {
                what: "action",
                index: 1,
                value: f64::NAN,
            }),
        };
        assert_eq!(
            err.to_string(),
            "env 4: action[1] is NaN; values must be finite"
        );
        assert!(EnvError::NeedsReset.to_string().starts_with("episode"));
    }
}
