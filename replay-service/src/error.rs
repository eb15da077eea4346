//! The crate's one error type and its one mapping to `tonic::Status`.

use mscv_replay::ReplayError;
use tonic::Status;

/// What goes wrong in the replay process, by what the caller does about it.
#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    /// A configuration value is out of range; raised once, at start.
    #[error("invalid config: {field} {why}")]
    InvalidConfig { field: &'static str, why: String },
    #[error(transparent)]
    ConfigFile(#[from] mscv_runtime::config_file::ConfigFileError),
    /// The replay table, the rate limiter or the shared-memory channel refused or failed.
    #[error(transparent)]
    Replay(#[from] ReplayError),
    /// A condition on the wire (not ready, stale, bad argument, shutting down), or the server.
    #[error(transparent)]
    Wire(#[from] mscv_proto::Error),
    /// The shared-memory ingest thread could not be started or ended abnormally.
    #[error("segment ingest thread: {0}")]
    Ingest(String),
}

impl ServiceError {
    pub(crate) fn config(field: &'static str, why: impl Into<String>) -> Self {
        ServiceError::InvalidConfig {
            field,
            why: why.into(),
        }
    }

    /// The one mapping to a status: wire conditions answer as every `mscv.v1` server does
    /// (`mscv_proto::to_status`); the rest are the server's fault.
    pub fn to_status(&self) -> Status {
        match self {
            ServiceError::Wire(e) => mscv_proto::to_status(e),
            _ => Status::internal(self.to_string()),
        }
    }
}

impl From<ServiceError> for Status {
    fn from(e: ServiceError) -> Self {
        e.to_status()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tonic::Code;

    #[test]
    fn wire_conditions_keep_their_codes() {
        let e = ServiceError::from(mscv_proto::Error::NotReady("3 of 10 steps".into()));
        assert_eq!(e.to_status().code(), Code::Unavailable);
        let e = ServiceError::from(mscv_proto::Error::Stale {
            what: "policy",
            version: 1,
            newest: 30,
        });
        assert_eq!(e.to_status().code(), Code::FailedPrecondition);
    }
}
