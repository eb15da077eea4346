//! `replay`: the replay service process. Flags, tracing, then [`mscv_replay_service::run`].

use anyhow::Context;
use clap::Parser;
use mscv_replay_service::ServiceArgs;

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let args = ServiceArgs::parse();
    mscv_proto::exit_on_panic();
    let shutdown = mscv_proto::shutdown_signal().context("cannot install signal handlers")?;
    args.log.init();
    let config = args.resolve()?;
    args.metrics.serve().await?;
    let listener = mscv_proto::listen(config.listen, args.listen_fd).await?;
    mscv_replay_service::run(config, listener, shutdown).await?;
    Ok(())
}
