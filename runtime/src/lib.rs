//! What every MSCV process runs on besides the wire: how it starts, logs, reads its settings,
//! stops, serves its metrics, and retries a peer that is not there.
//!
//! A crate of its own because none of it is the schema: `mscv-proto` is the `mscv.v1` wire
//! (the schema, its generated code and conversions, and the gRPC server and client plumbing),
//! and changes when the wire does; these helpers change for other reasons, and a crate that
//! needs one of them (config layering, backoff) should not have to take the generated code and
//! its protoc build with it. `mscv-proto` depends on this crate (its servers and clients take
//! their TLS settings and error text from here), never the other way round, so nothing here
//! names a message of the schema: [`follow`] follows any stream whose messages say their
//! version, and `mscv-proto` says it of its snapshots.
//!
//! # Layout
//! - [`start_process`]: the start every service binary shares ([`exit_on_panic`], the signal
//!   handlers of [`shutdown_signal`], the tracing subscriber of [`logging`]).
//! - [`backoff`]: exponential backoff with jitter for reconnects and retried deliveries, shared
//!   by every process that dials a peer, and the error-chain formatting of their log lines.
//! - [`follow`]: the one loop that follows a peer's stream of versioned snapshots.
//! - [`config_file`]: defaults, then a TOML file, then flags ([`apply_flags!`]), the layering
//!   every binary's configuration goes through.
//! - [`tls`]: TLS between hosts, from `MSCV_TLS_CERT`/`MSCV_TLS_KEY` (servers) and
//!   `MSCV_TLS_CA` (clients).
//! - [`logging`]: tracing to stderr, as text or JSON (`--log-format`).
//! - [`signal`]: SIGINT and SIGTERM as a future.
//! - [`telemetry`]: Prometheus metrics on `--metrics-listen` ([`telemetry::MetricsArgs`]).
//! - [`Error`]: the crate's one error type.

pub mod backoff;
pub mod config_file;
mod error;
pub mod follow;
pub mod logging;
pub mod signal;
pub mod telemetry;
pub mod tls;

pub use error::Error;
pub use signal::shutdown_signal;

/// Makes a panic on any thread end the process (exit status 101) after the usual message.
///
/// A service thread that panics (replay's shared-memory ingest, a tokio task serving an rpc)
/// would otherwise die alone and leave the process half alive: still answering health checks,
/// no longer doing its job. Exiting lets the supervisor or the orchestrator restart it. Every
/// binary calls this first thing in `main`.
pub fn exit_on_panic() {
    let default = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        default(info);
        let thread = std::thread::current();
        tracing::error!(
            thread = thread.name().unwrap_or("unnamed"),
            "a thread panicked; exiting so that the process is restarted whole"
        );
        std::process::exit(101);
    }));
}

/// The start every service binary shares: [`exit_on_panic`], the signal handlers (the future
/// resolves on the first SIGINT or SIGTERM), and the tracing subscriber of `log`. Call first in
/// `main`, inside the tokio runtime.
pub fn start_process(
    log: &logging::LogArgs,
) -> Result<impl std::future::Future<Output = ()> + Send + 'static, Error> {
    exit_on_panic();
    let shutdown = shutdown_signal().map_err(|e| Error::BadSetting {
        name: "signals",
        reason: format!("cannot install signal handlers: {e}"),
    })?;
    log.init();
    Ok(shutdown)
}
