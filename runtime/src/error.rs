//! The crate's error type. Its messages are the ones `mscv_proto::Error` gives the same
//! conditions, and it converts into that one, so that a server's start-up fails alike whether
//! its TLS files or its own settings are wrong.

use std::net::SocketAddr;

/// A setting the process cannot run with, or a listener it cannot bind.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A setting (from the environment or a flag) that does not parse or cannot be used.
    #[error("bad setting {name}: {reason}")]
    BadSetting { name: &'static str, reason: String },
    #[error("cannot bind {addr}: {source}")]
    Bind {
        addr: SocketAddr,
        source: std::io::Error,
    },
}
