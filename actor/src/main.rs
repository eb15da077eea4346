//! `actor`: the actor process. Flags, tracing, then [`mscv_actor::run`].

use anyhow::Context;
use clap::Parser;
use mscv_actor::ActorArgs;

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() -> anyhow::Result<()> {
    let args = ActorArgs::parse();
    mscv_proto::exit_on_panic();
    let shutdown = mscv_proto::shutdown_signal().context("cannot install signal handlers")?;
    args.log.init();
    let config = args.resolve()?;
    args.metrics.serve().await?;
    mscv_actor::run(config, shutdown).await?;
    Ok(())
}
