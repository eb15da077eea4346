//! Serve-only policy replicas (`policy-server`): a `PolicyService` that follows another one's
//! `WatchPolicy` (the training learner's, or another replica's) and answers `Act`, `GetPolicy`,
//! `WatchPolicy` and `Status` from the versions it received. It holds nothing that is not
//! upstream, so any number of replicas can run behind an orchestrator's load balancer, and a
//! restarted one simply follows again. `PublishPolicy` is refused: versions come from upstream
//! only.

use std::sync::Arc;

use mscv_algo::probe::accept_policy;
use mscv_proto::client::open_policies;
use mscv_proto::{Auth, BearerToken, v1};
use mscv_runtime::backoff::BackoffConfig;
use mscv_runtime::follow::{Follow, follow};
use tokio::net::TcpListener;
use tokio::sync::OnceCell;
use tokio_util::sync::CancellationToken;
use tracing::{info, warn};

use crate::error::Error;
use crate::service::{self, ActLimits, PolicyState};

/// What a replica follows and keeps.
#[derive(Debug, Clone)]
pub struct Replica {
    /// The `PolicyService` to follow: `host:port` or a URI.
    pub upstream: String,
    /// Versions kept for `GetPolicy` and pinned `Act` calls.
    pub retain_versions: usize,
    pub backoff: BackoffConfig,
    /// How its `Act` sheds load.
    pub act: ActLimits,
}

/// Follows `replica.upstream` and, from its first version on, serves on `listener` until
/// `shutdown` resolves. Before the first version arrives nothing listens for calls (the
/// socket's backlog holds early callers): there is nothing to answer with yet.
pub async fn run(
    replica: Replica,
    listener: TcpListener,
    shutdown: impl std::future::Future<Output = ()>,
) -> Result<(), Error> {
    let state: Arc<OnceCell<Arc<PolicyState>>> = Arc::new(OnceCell::new());
    let stop = CancellationToken::new();
    // cancelled once the first version is taken: a one-shot event that any number of waiters see
    let first = CancellationToken::new();
    let how = Follow::new("policy", replica.upstream.clone(), replica.backoff);
    let upstream = replica.upstream.clone();
    let mut follower = {
        let state = state.clone();
        let stop = stop.clone();
        let first = first.clone();
        tokio::spawn(async move {
            follow(
                &how,
                Some(stop),
                |have| open_policies(&upstream, BearerToken::default(), have),
                |m: v1::PolicySnapshot| {
                    let state = state.clone();
                    let first = first.clone();
                    let upstream = upstream.clone();
                    async move {
                        take(
                            &state,
                            m,
                            &upstream,
                            (replica.retain_versions, replica.act),
                            &first,
                        );
                        Ok::<(), Error>(())
                    }
                },
            )
            .await
        })
    };
    let mut shutdown = std::pin::pin!(shutdown);
    let arrived = tokio::select! {
        biased;
        () = first.cancelled() => true,
        () = &mut shutdown => false,
        // the follower ended (it only does when stopped, or by a panic) before any version came:
        // there will be nothing to serve
        _ = &mut follower => return Ok(()),
    };
    if !arrived {
        stop.cancel();
        let _ = follower.await;
        return Ok(());
    }
    let state = state.get().expect("set before the first signal").clone();
    let served = service::serve(state, Auth::open(), listener, shutdown).await;
    stop.cancel();
    let _ = follower.await;
    served
}

/// One received version: the first makes the state (its task and sizes are then fixed), later
/// ones are checked against it; a refused one is logged and skipped.
fn take(
    state: &OnceCell<Arc<PolicyState>>,
    m: v1::PolicySnapshot,
    upstream: &str,
    (retain, act): (usize, ActLimits),
    first: &CancellationToken,
) {
    let version = m.version;
    let result = match state.get() {
        Some(s) => s.publish_followed(m).map(|_| ()),
        None => first_state(&m, upstream, retain).map(|s| {
            s.set_act_limits(act);
            let _ = state.set(s);
            first.cancel();
        }),
    };
    match result {
        Ok(()) => {
            metrics::gauge!("mscv_policy_server_version").set(version as f64);
            info!(version, "policy version taken");
        }
        Err(e) => {
            metrics::counter!("mscv_policy_server_refused_total").increment(1);
            warn!(version, error = %e, "upstream policy version refused; keeping the current one");
        }
    }
}

fn first_state(
    m: &v1::PolicySnapshot,
    upstream: &str,
    retain: usize,
) -> Result<Arc<PolicyState>, Error> {
    // the one acceptance path of incoming policies: a replica takes its task and sizes from
    // its upstream's first snapshot, so only consistency and validation apply here
    let snapshot = accept_policy(m.wire(), None, None).map_err(|r| mscv_proto::Error::Invalid {
        field: r.field(),
        reason: r.to_string(),
    })?;
    let state = PolicyState::new(&m.env_id, "follower", &snapshot, retain)?;
    state.set_follows(upstream);
    state.set_incarnation(m.incarnation);
    Ok(state)
}
