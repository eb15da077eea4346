//! `model-trainer`: parses flags, sets up logging, binds the listener and calls
//! [`mscv_model_trainer::run`] until SIGINT or SIGTERM.

use clap::Parser;
use mscv_model_trainer::{Args, run};

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let shutdown = mscv_runtime::start_process(&args.log)?;
    let config = args.resolve()?;
    args.metrics.serve().await?;
    let listener = mscv_proto::listen(config.listen, args.listen_fd).await?;
    run(config, listener, shutdown).await?;
    Ok(())
}
