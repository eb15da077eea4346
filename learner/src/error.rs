//! The error type of the learner's distributed side ([`crate::service`], [`crate::distributed`])
//! and its one mapping to `tonic::Status`.

use std::path::PathBuf;

use tonic::Status;

use crate::checkpoint::CheckpointError;
use crate::config::ConfigError;

/// Everything the distributed learner reports, named by what went wrong.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    #[error("algorithm: {0}")]
    Algo(#[from] mscv_algo::AlgoError),
    #[error("environment: {0}")]
    Env(#[from] mscv_envs::EnvError),
    #[error("metrics: {0}")]
    Metrics(#[from] mscv_metrics::MetricsError),
    /// A wire-level condition: bad request, unknown version, bind failure, bad token.
    #[error(transparent)]
    Wire(#[from] mscv_proto::Error),
    /// Another service answered a call with an error retrying cannot fix. Shown as the status's
    /// code, message and sources (a transport error says what happened only in its sources).
    #[error("{service} refused {call}: {}: {}", .status.code(), mscv_runtime::backoff::status_chain(.status))]
    Refused {
        service: &'static str,
        call: &'static str,
        status: Status,
    },
    /// A batch or snapshot from another service that does not fit this run.
    #[error("unusable {what} from {service}: {reason}")]
    Unusable {
        service: &'static str,
        what: &'static str,
        reason: String,
    },
    /// Nothing arrived for `cluster.stall_timeout_secs`.
    #[error("no {what} after {secs} s: {detail}")]
    Stalled {
        what: &'static str,
        secs: u64,
        detail: String,
    },
    /// Someone else published the version this learner was about to publish.
    #[error("policy version {version} was published by another trainer; this learner is at {ours}")]
    Superseded { version: u64, ours: u64 },
    #[error("io on {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    /// The report files (summary.json, the PNG).
    #[error("report: {0}")]
    Report(String),
    /// A task or blocking thread panicked.
    #[error("internal: {0}")]
    Internal(String),
}

impl Error {
    /// An io error on `path`, for `map_err`.
    pub fn io(path: impl Into<PathBuf>) -> impl FnOnce(std::io::Error) -> Error {
        let path = path.into();
        move |source| Error::Io { path, source }
    }
}

/// The one mapping to `tonic::Status`: wire conditions keep the code `mscv-proto` gives them
/// (INVALID_ARGUMENT, NOT_FOUND, ALREADY_EXISTS, ...); everything else is INTERNAL.
impl From<Error> for Status {
    fn from(err: Error) -> Self {
        match err {
            Error::Wire(e) => e.into(),
            other => Status::internal(other.to_string()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tonic::Code;

    #[test]
    fn wire_errors_keep_their_code_and_the_rest_are_internal() {
        let e = Error::from(mscv_proto::Error::UnknownVersion {
            what: "policy",
            version: 3,
        });
        assert_eq!(Status::from(e).code(), Code::NotFound);
        let e = Error::Internal("boom".into());
        assert_eq!(Status::from(e).code(), Code::Internal);
    }
}
