//! `actor`: the actor process. Flags, tracing, then [`mscv_actor::run`].

use std::io::IsTerminal;

use clap::Parser;
use mscv_actor::{ActorArgs, LogFormat};
use tracing_subscriber::EnvFilter;

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() -> anyhow::Result<()> {
    let args = ActorArgs::parse();
    init_tracing(args.log_format);
    let config = args.resolve()?;
    mscv_actor::run(config, shutdown_signal()).await?;
    Ok(())
}

/// Logs go to stderr, colored only on a terminal and without `NO_COLOR`; `RUST_LOG` filters
/// (default `info`); `--log-format json` writes one JSON object per line.
fn init_tracing(format: LogFormat) {
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info"));
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal() && std::env::var_os("NO_COLOR").is_none());
    match format {
        LogFormat::Text => builder.init(),
        LogFormat::Json => builder.json().init(),
    }
}

/// SIGINT or SIGTERM.
async fn shutdown_signal() {
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(e) => {
                tracing::warn!(error = %e, "cannot listen for sigterm");
                std::future::pending::<()>().await;
            }
        }
    };
    tokio::select! {
        _ = tokio::signal::ctrl_c() => {}
        () = term => {}
    }
}
