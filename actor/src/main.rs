//! `actor`: the actor process. Flags, tracing, then [`mscv_actor::run`].

use std::io::IsTerminal;

use anyhow::Context;
use clap::Parser;
use mscv_actor::{ActorArgs, LogFormat};
use tracing_subscriber::EnvFilter;

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() -> anyhow::Result<()> {
    let args = ActorArgs::parse();
    mscv_proto::exit_on_panic();
    let shutdown = mscv_proto::shutdown_signal().context("cannot install signal handlers")?;
    init_tracing(args.log_format);
    let config = args.resolve()?;
    mscv_actor::run(config, shutdown).await?;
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
