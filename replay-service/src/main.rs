//! `replay`: the replay service process. Flags, tracing, then [`mscv_replay_service::run`].

use clap::Parser;
use mscv_replay_service::ServiceArgs;

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let args = ServiceArgs::parse();
    let shutdown = mscv_runtime::start_process(&args.log)?;
    let config = args.resolve()?;
    args.metrics.serve().await?;
    let listener = mscv_proto::listen(config.listen, args.listen_fd).await?;
    mscv_replay_service::run(config, listener, shutdown).await?;
    Ok(())
}
