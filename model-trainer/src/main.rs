//! `model-trainer`: parses flags, sets up logging, binds the listener and calls
//! [`mscv_model_trainer::run`] until SIGINT or SIGTERM.

use anyhow::Context;
use clap::Parser;
use mscv_model_trainer::{Args, run};
use std::io::IsTerminal;
use tracing_subscriber::EnvFilter;

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    mscv_proto::exit_on_panic();
    let shutdown = mscv_proto::shutdown_signal().context("cannot install signal handlers")?;
    // colored only on a terminal and without NO_COLOR, so that log files stay plain text
    tracing_subscriber::fmt()
        .with_env_filter(EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()))
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal() && std::env::var_os("NO_COLOR").is_none())
        .init();
    let config = args.resolve()?;
    let listener = mscv_proto::listen(config.listen, args.listen_fd).await?;
    run(config, listener, shutdown).await?;
    Ok(())
}
