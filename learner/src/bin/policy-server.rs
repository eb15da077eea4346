//! `policy-server`: a serve-only `PolicyService` replica that follows a learner (or another
//! replica) and answers Act, GetPolicy, WatchPolicy and Status. See `mscv_learner::follower`.

use std::net::SocketAddr;

use clap::Parser;
use mscv_learner::follower::{self, Replica};
use mscv_runtime::backoff::BackoffConfig;

/// Serves the policy a learner trains, without training: follows the upstream's WatchPolicy
/// and answers Act, GetPolicy, WatchPolicy and Status from the versions received. Stateless:
/// run as many replicas as the load needs, behind any load balancer; a restarted one follows
/// again. PublishPolicy is refused (versions come from upstream only).
#[derive(Debug, Parser)]
#[command(name = "policy-server", version)]
struct Args {
    /// The PolicyService to follow: the learner's, or another replica's (host:port or URI).
    #[arg(long, default_value = "127.0.0.1:50051")]
    upstream: String,
    /// Where to serve (loopback unless told otherwise; port 0 picks a free one, logged).
    #[arg(long, default_value = "127.0.0.1:50061")]
    listen: SocketAddr,
    /// Serve on this inherited listening socket instead of binding `--listen`.
    #[arg(long)]
    listen_fd: Option<i32>,
    /// Versions kept for GetPolicy and for Act calls pinned to a version.
    #[arg(long, default_value_t = 4)]
    retain_versions: usize,
    /// Act calls computed at once, on threads of their own; 0: one per core.
    #[arg(long, default_value_t = 0)]
    act_concurrency: usize,
    /// Act calls that may wait for a turn (each within its deadline); one more is refused with
    /// RESOURCE_EXHAUSTED. 0: four per concurrent call.
    #[arg(long, default_value_t = 0)]
    act_queue: usize,
    #[command(flatten)]
    log: mscv_runtime::logging::LogArgs,
    #[command(flatten)]
    metrics: mscv_runtime::telemetry::MetricsArgs,
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let shutdown = mscv_runtime::start_process(&args.log)?;
    anyhow::ensure!(
        args.retain_versions > 0,
        "--retain-versions must be positive"
    );
    mscv_proto::client::check_address(&args.upstream)?;
    args.metrics.serve().await?;
    let listener = mscv_proto::listen(args.listen, args.listen_fd).await?;
    tracing::info!(upstream = %args.upstream, listen = ?listener.local_addr().ok(), "policy server starting");
    let replica = Replica {
        upstream: args.upstream,
        retain_versions: args.retain_versions,
        backoff: BackoffConfig::default(),
        act: mscv_learner::service::ActLimits::new(args.act_concurrency, args.act_queue),
    };
    follower::run(replica, listener, shutdown).await?;
    Ok(())
}
