//! `actor`: the actor process. Flags, tracing, then [`mscv_actor::run`].

use clap::Parser;
use mscv_actor::ActorArgs;

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() -> anyhow::Result<()> {
    let args = ActorArgs::parse();
    let shutdown = mscv_runtime::start_process(&args.log)?;
    let config = args.resolve()?;
    args.metrics.serve().await?;
    mscv_actor::run(config, shutdown).await?;
    Ok(())
}
