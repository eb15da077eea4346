//! The crate's error type and its one mapping to `tonic::Status`.
//!
//! Service implementations return [`Error`] values for the conditions their callers handle
//! (a bad shape, data not ready yet, an unknown version) and turn them into a status with
//! [`to_status`] (or `?` through `From<Error> for Status`), so that every server answers the same
//! condition with the same code.

use std::net::SocketAddr;
use std::time::Duration;

use mscv_types::DataError;
use tonic::{Code, Status};

/// Everything that goes wrong on the wire, named by what the caller does about it.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A message broke a size, flag or finiteness rule of `mscv-types`.
    #[error(transparent)]
    Data(#[from] DataError),
    /// A required message field was absent.
    #[error("missing field {0}")]
    MissingField(&'static str),
    /// A message is well-sized but inconsistent (e.g. a terminated step that is no boundary).
    #[error("invalid {field}: {reason}")]
    Invalid { field: &'static str, reason: String },
    /// What was asked for does not exist yet; asking again later may succeed.
    #[error("not ready: {0}")]
    NotReady(String),
    /// The request refers to something that can no longer be served (e.g. a batch of a version
    /// whose steps replay has dropped); asking again will not help.
    #[error("{what} version {version} is stale, newest is {newest}")]
    Stale {
        what: &'static str,
        version: u64,
        newest: u64,
    },
    /// The version was never published or is no longer retained.
    #[error("unknown {what} version {version}")]
    UnknownVersion { what: &'static str, version: u64 },
    /// Publishing a version that exists: snapshots are immutable.
    #[error("{what} version {version} already exists")]
    VersionExists { what: &'static str, version: u64 },
    /// A state-changing rpc without the right bearer token.
    #[error("missing or wrong bearer token")]
    Unauthenticated,
    /// A configured token cannot travel in a header.
    #[error("bad token: {0}")]
    BadToken(&'static str),
    /// A client or server setting (e.g. from the environment) that does not parse.
    #[error("bad setting {name}: {reason}")]
    BadSetting { name: &'static str, reason: String },
    /// An address that does not parse.
    #[error("bad address {addr:?}: {reason}")]
    BadAddress { addr: String, reason: String },
    #[error("cannot bind {addr}: {source}")]
    Bind {
        addr: SocketAddr,
        source: std::io::Error,
    },
    /// `--listen-fd` names a descriptor that is not an inherited listening TCP socket.
    #[error("file descriptor {fd} is not a listening socket to serve on: {reason}")]
    InheritedListener { fd: i32, reason: String },
    #[error("transport: {0}")]
    Transport(#[from] tonic::transport::Error),
    /// A connection attempt, name lookup included, did not finish in time.
    #[error("connecting to {addr} took over {after:?} (name lookup, TCP, TLS and HTTP/2 included)")]
    ConnectTimeout { addr: String, after: Duration },
    #[error("reflection: {0}")]
    Reflection(#[from] tonic_reflection::server::Error),
    /// The server is shutting down.
    #[error("shutting down")]
    ShuttingDown,
    /// The request is well-formed but the server's state does not allow it now (e.g. an
    /// external PublishPolicy while the learner trains).
    #[error("{0}")]
    Precondition(String),
}

/// Refuses a version that cannot follow `newest` from the same publisher
/// ([`mscv_runtime::follow::implausible_version`]): the last u64, whose successor wraps, or one
/// more than 2^32 past the newest. INVALID_ARGUMENT naming the version.
pub fn check_next_version(what: &'static str, newest: u64, version: u64) -> Result<(), Error> {
    match mscv_runtime::follow::implausible_version(Some(newest), version) {
        None => Ok(()),
        Some(why) => Err(Error::Invalid {
            field: "version",
            reason: format!("{what} {why}; refused"),
        }),
    }
}

impl Error {
    /// The gRPC code that [`to_status`] answers this error with.
    pub fn code(&self) -> Code {
        match self {
            Error::Data(_) | Error::MissingField(_) | Error::Invalid { .. } => {
                Code::InvalidArgument
            }
            // UNAVAILABLE is the code gRPC clients treat as "retry": the data may arrive.
            Error::NotReady(_)
            | Error::ShuttingDown
            | Error::Transport(_)
            | Error::ConnectTimeout { .. } => Code::Unavailable,
            Error::Stale { .. } | Error::Precondition(_) => Code::FailedPrecondition,
            Error::UnknownVersion { .. } => Code::NotFound,
            Error::VersionExists { .. } => Code::AlreadyExists,
            Error::Unauthenticated => Code::Unauthenticated,
            Error::BadToken(_)
            | Error::BadSetting { .. }
            | Error::BadAddress { .. }
            | Error::Bind { .. }
            | Error::InheritedListener { .. }
            | Error::Reflection(_) => Code::Internal,
        }
    }
}

/// The one mapping from [`Error`] to `tonic::Status`: the code of [`Error::code`], the error's
/// message.
pub fn to_status(err: &Error) -> Status {
    Status::new(err.code(), err.to_string())
}

/// The runtime's errors (TLS files, signal handlers, the metrics listener) as this crate says
/// the same conditions, so that they answer with the same message and code.
impl From<mscv_runtime::Error> for Error {
    fn from(err: mscv_runtime::Error) -> Self {
        match err {
            mscv_runtime::Error::BadSetting { name, reason } => Error::BadSetting { name, reason },
            mscv_runtime::Error::Bind { addr, source } => Error::Bind { addr, source },
        }
    }
}

impl From<Error> for Status {
    fn from(err: Error) -> Self {
        to_status(&err)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_condition_maps_to_its_code() {
        let cases = [
            (
                Error::Data(DataError::NonFinite {
                    field: "rewards",
                    index: 2,
                }),
                Code::InvalidArgument,
            ),
            (Error::MissingField("header"), Code::InvalidArgument),
            (Error::NotReady("10 of 100 steps".into()), Code::Unavailable),
            (
                Error::Stale {
                    what: "policy",
                    version: 1,
                    newest: 3,
                },
                Code::FailedPrecondition,
            ),
            (
                Error::UnknownVersion {
                    what: "policy",
                    version: 9,
                },
                Code::NotFound,
            ),
            (
                Error::VersionExists {
                    what: "model",
                    version: 2,
                },
                Code::AlreadyExists,
            ),
            (Error::Unauthenticated, Code::Unauthenticated),
        ];
        for (err, code) in cases {
            assert_eq!(to_status(&err).code(), code, "{err}");
        }
    }

    #[test]
    fn status_carries_the_lowercase_message() {
        let status = Status::from(Error::from(DataError::NonFinite {
            field: "rewards",
            index: 2,
        }));
        assert_eq!(status.message(), "non-finite value in rewards at index 2");
        let status = Status::from(Error::UnknownVersion {
            what: "policy",
            version: 9,
        });
        assert_eq!(status.message(), "unknown policy version 9");
    }
}
