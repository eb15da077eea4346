//! The async side: what comes in over the network, moved to the training thread.
//!
//! - [`watch_policies`]: the learner's policy stream, reconnected with backoff, decoded, checked
//!   and handed on through a `watch` channel (the trainer only ever wants the newest).
//! - [`wait_for_replay`]: polls replay's `Stats` until it holds `min_replay_steps`.
//! - [`watch_batches`]: polls replay's `Stats` until the newest policy's batch is in replay,
//!   which starts the gate's count for that batch.
//! - [`prefetch`]: one task per kind of batch keeps a bounded channel of sampled batches full,
//!   so that the training thread rarely waits on a round trip. UNAVAILABLE (replay has no
//!   window or transition yet) and transport errors back off and retry.
//!
//! Every loop ends, with `Ok`, when the stop token is cancelled. Errors returned are the ones
//! that retrying cannot fix (wrong dimensions or task).

use std::sync::Arc;
use std::time::Duration;

use mscv_algo::policy::PolicySnapshot;
use mscv_proto::BearerToken;
use mscv_proto::client::{self, ReplayClient};
use mscv_proto::v1::{self, ReplayStatsRequest, SampleTransitionsRequest, SampleWindowsRequest};
use mscv_runtime::backoff::{Backoff, BackoffConfig, error_chain, status_chain};
use mscv_runtime::follow::{self, Follow};
use mscv_types::{TransitionBatch, WindowBatch};
use tokio::sync::{mpsc, watch};
use tokio_util::sync::CancellationToken;
use tonic::Code;
use tonic::transport::Channel;
use tracing::{debug, info, warn};

use crate::error::Error;

/// Retries of the model trainer's calls: it is a local peer of replay and the learner, and
/// waits on them, so it retries sooner than the actors' default.
const RETRY: BackoffConfig = BackoffConfig {
    initial_ms: 50,
    max_ms: 2000,
};

/// Connects to `addr`, retrying with backoff; `None` if stopped first. Once connected, the
/// channel reconnects by itself.
async fn connect(what: &'static str, addr: &str, stop: &CancellationToken) -> Option<Channel> {
    let mut backoff = Backoff::new(RETRY);
    loop {
        match client::connect(addr).await {
            Ok(ch) => {
                info!(what, addr, "connected");
                return Some(ch);
            }
            Err(e) => {
                let error = error_chain(&e);
                if backoff.attempt() == 0 {
                    warn!(what, addr, error, "cannot connect, retrying");
                } else {
                    debug!(what, addr, error, "cannot connect, retrying");
                }
            }
        }
        if !backoff.wait(stop).await {
            return None;
        }
    }
}

pub(crate) async fn replay_client(
    addr: &str,
    token: &BearerToken,
    stop: &CancellationToken,
) -> Option<ReplayClient> {
    let ch = connect("replay", addr, stop).await?;
    Some(client::replay_client(ch, token.clone()))
}

/// What a policy must match to be used.
#[derive(Debug, Clone)]
pub(crate) struct Expected {
    pub env: String,
    pub obs_dim: usize,
    pub act_dim: usize,
}

impl Expected {
    fn dims(&self, what: &'static str, n: usize, m: usize) -> Result<(), Error> {
        if (n, m) == (self.obs_dim, self.act_dim) {
            Ok(())
        } else {
            Err(Error::DimMismatch {
                what,
                got_obs: n,
                got_act: m,
                obs_dim: self.obs_dim,
                act_dim: self.act_dim,
            })
        }
    }
}

/// Follows the learner's policy stream; publishes each newer policy on `out`. A policy of
/// another task or other dimensions ends it with an error (no reconnect can fix that); one that
/// does not decode or validate is skipped.
pub(crate) async fn watch_policies(
    addr: String,
    token: BearerToken,
    expected: Expected,
    out: watch::Sender<Option<Arc<PolicySnapshot>>>,
    stop: CancellationToken,
) -> Result<(), Error> {
    let how = Follow::new("policy", addr.clone(), RETRY);
    follow::follow(
        &how,
        Some(stop),
        |have| client::open_policies(&addr, token.clone(), have),
        |p: v1::PolicySnapshot| {
            let result = accept_policy(p, &expected).map(|snapshot| {
                if let Some(s) = snapshot {
                    debug!(version = s.version, "policy received");
                    out.send_replace(Some(Arc::new(s)));
                }
            });
            std::future::ready(result)
        },
    )
    .await
}

/// Checks a streamed policy through the one acceptance path
/// ([`mscv_algo::probe::accept_policy`]); what a refusal means is this receiver's choice: `None`
/// (skipped, with a warning) if it does not decode, disagrees with its message or fails
/// validation, an error if it is for another task or other dimensions (no reconnect fixes
/// that).
fn accept_policy(
    p: v1::PolicySnapshot,
    expected: &Expected,
) -> Result<Option<PolicySnapshot>, Error> {
    use mscv_algo::probe::PolicyRefusal;
    let accepted = mscv_algo::probe::accept_policy(
        p.wire(),
        Some(&expected.env),
        Some((expected.obs_dim, expected.act_dim)),
    );
    match accepted {
        Ok(s) => Ok(Some(s)),
        Err(PolicyRefusal::OtherTask { got, expected }) => {
            Err(Error::EnvMismatch { got, expected })
        }
        Err(PolicyRefusal::OtherDims { what, got, .. }) => {
            expected.dims(
                if what == "message dims" {
                    "policy"
                } else {
                    what
                },
                got.0,
                got.1,
            )?;
            Ok(None)
        }
        Err(why) => {
            warn!(version = p.version, %why, "unusable policy, skipped");
            Ok(None)
        }
    }
}

/// Returns once replay holds at least `min_steps` steps: `true`, or `false` if stopped first.
pub(crate) async fn wait_for_replay(
    client: &mut ReplayClient,
    min_steps: u64,
    stop: &CancellationToken,
) -> bool {
    let mut backoff = Backoff::new(RETRY);
    let mut logged = false;
    loop {
        let call = client.stats(ReplayStatsRequest {});
        let r = tokio::select! {
            r = call => r,
            () = stop.cancelled() => return false,
        };
        match r {
            Ok(s) => {
                let steps = s.into_inner().steps;
                if steps >= min_steps {
                    info!(steps, min_steps, "replay ready");
                    return true;
                }
                if !logged {
                    info!(steps, min_steps, "waiting for replay");
                    logged = true;
                }
                // replay answers and data arrives steadily: poll at a fixed pace
                backoff.reset();
                tokio::select! {
                    () = tokio::time::sleep(Duration::from_millis(200)) => continue,
                    () = stop.cancelled() => return false,
                }
            }
            Err(status) => {
                if backoff.attempt() == 0 {
                    warn!(code = ?status.code(), reason = %status_chain(&status), "replay stats failed, retrying");
                }
            }
        }
        if !backoff.wait(stop).await {
            return false;
        }
    }
}

/// A stream of distinct sampling seeds derived from the configured seed (splitmix64), so that
/// equal seeds and equal replay contents give equal batches.
#[derive(Debug, Clone)]
pub(crate) struct Seeds(u64);

impl Seeds {
    pub fn new(seed: u64, stream: u64) -> Self {
        Seeds(seed ^ stream.wrapping_mul(0xa076_1d64_78bd_642f))
    }

    pub fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }
}

/// Which batches a prefetch task samples.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Kind {
    /// `count` windows of `k` steps, for the model.
    Windows { count: u32, k: u32 },
    /// `count` transitions, for the value function.
    Transitions { count: u32 },
}

/// A sampled batch of either kind, with the newest learner batch that was in replay when it was
/// asked for: an update counts toward batch v only on data sampled after batch v was there.
#[derive(Debug)]
pub(crate) enum Sampled {
    Windows(WindowBatch, Option<u64>),
    Transitions(TransitionBatch, Option<u64>),
}

/// A learner batch in replay: replay held `steps` (at least the batch size) of policy
/// `version` when the model trainer saw it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct BatchIn {
    pub version: u64,
    pub steps: u64,
}

/// How often replay's Stats is read while a new policy's batch is still on its way.
const BATCH_POLL: Duration = Duration::from_millis(50);

/// Tells the training thread when the batch of the newest policy is in replay: once replay's
/// Stats shows at least `batch_steps` steps of it. Algorithm 1 trains the model and the value
/// function on batch v after it is collected; counting from the policy's publication instead
/// would let the learner use, for batch v, a model that never saw a step of it.
pub(crate) async fn watch_batches(
    mut client: ReplayClient,
    batch_steps: u64,
    mut policies: watch::Receiver<Option<Arc<PolicySnapshot>>>,
    tx: watch::Sender<Option<BatchIn>>,
    stop: CancellationToken,
) -> Result<(), Error> {
    let mut backoff = Backoff::new(RETRY);
    loop {
        if stop.is_cancelled() {
            return Ok(());
        }
        let newest = policies.borrow_and_update().as_ref().map(|p| p.version);
        let have = tx.borrow().map(|b| b.version);
        let Some(v) = newest.filter(|&v| have.is_none_or(|h| v > h)) else {
            tokio::select! {
                r = policies.changed() => if r.is_err() { return Ok(()) },
                () = stop.cancelled() => return Ok(()),
            }
            continue;
        };
        let r = tokio::select! {
            r = client.stats(ReplayStatsRequest {}) => r,
            () = stop.cancelled() => return Ok(()),
        };
        match r {
            Ok(s) => {
                backoff.reset();
                let steps = s
                    .into_inner()
                    .versions
                    .iter()
                    .find(|x| x.policy_version == v)
                    .map_or(0, |x| x.steps);
                if steps >= batch_steps {
                    debug!(version = v, steps, "batch in replay");
                    tx.send_replace(Some(BatchIn { version: v, steps }));
                    continue;
                }
                tokio::select! {
                    () = tokio::time::sleep(BATCH_POLL) => {}
                    () = stop.cancelled() => return Ok(()),
                }
            }
            Err(status) => {
                if backoff.attempt() == 0 {
                    warn!(code = ?status.code(), reason = %status_chain(&status), "replay stats failed, retrying");
                }
                if !backoff.wait(&stop).await {
                    return Ok(());
                }
            }
        }
    }
}

/// Keeps `out` full of freshly sampled batches of `kind`. Ends when stopped or when the
/// receiver is gone; fails on data of the wrong dimensions.
pub(crate) async fn prefetch(
    mut client: ReplayClient,
    kind: Kind,
    mut seeds: Seeds,
    expected: Expected,
    batches: watch::Receiver<Option<BatchIn>>,
    out: mpsc::Sender<Sampled>,
    stop: CancellationToken,
) -> Result<(), Error> {
    let mut backoff = Backoff::new(RETRY);
    let what = match kind {
        Kind::Windows { .. } => "windows",
        Kind::Transitions { .. } => "transitions",
    };
    while !stop.is_cancelled() {
        let seed = Some(seeds.next());
        // read before the request leaves: what replay held when it sampled is at least this
        let after = batches.borrow().map(|b| b.version);
        let call = async {
            match kind {
                Kind::Windows { count, k } => {
                    let req = SampleWindowsRequest {
                        count,
                        k,
                        seed,
                        min_policy_version: None,
                    };
                    client.sample_windows(req).await.map(|r| {
                        WindowBatch::try_from(r.into_inner()).map(|w| Sampled::Windows(w, after))
                    })
                }
                Kind::Transitions { count } => {
                    let req = SampleTransitionsRequest {
                        count,
                        seed,
                        min_policy_version: None,
                    };
                    client.sample_transitions(req).await.map(|r| {
                        TransitionBatch::try_from(r.into_inner())
                            .map(|t| Sampled::Transitions(t, after))
                    })
                }
            }
        };
        let r = tokio::select! {
            r = call => r,
            () = stop.cancelled() => break,
        };
        match r {
            Ok(Ok(batch)) => {
                let (n, m) = match &batch {
                    Sampled::Windows(w, _) => (w.obs_dim, w.act_dim),
                    Sampled::Transitions(t, _) => (t.obs_dim, t.act_dim),
                };
                expected.dims("replay data", n, m)?;
                if backoff.attempt() > 0 {
                    info!(what, "replay sampling resumed");
                }
                backoff.reset();
                tokio::select! {
                    sent = out.send(batch) => if sent.is_err() { break },
                    () = stop.cancelled() => break,
                }
                continue;
            }
            Ok(Err(e)) => warn!(what, error = %e, "replay sent a malformed batch, skipped"),
            Err(status) if status.code() == Code::Unavailable => {
                if backoff.attempt() == 0 {
                    info!(
                        what,
                        reason = %status_chain(&status),
                        "replay not ready, backing off"
                    );
                }
            }
            Err(status) => {
                if backoff.attempt() == 0 {
                    warn!(what, code = ?status.code(), reason = %status_chain(&status), "sampling failed, backing off");
                }
            }
        }
        if !backoff.wait(&stop).await {
            break;
        }
    }
    Ok(())
}

/// For a budget that follows the need: once per batch that arrives in replay, `count` windows
/// of `k` steps drawn from that batch's own steps (`min_policy_version`), the windows the
/// gate's checks measure the model on. Ends when stopped or when the receiver is gone.
pub(crate) async fn holdouts(
    mut client: ReplayClient,
    (count, k): (u32, u32),
    mut seeds: Seeds,
    expected: Expected,
    mut batches: watch::Receiver<Option<BatchIn>>,
    out: mpsc::Sender<(u64, WindowBatch)>,
    stop: CancellationToken,
) -> Result<(), Error> {
    let mut backoff = Backoff::new(RETRY);
    let mut done: Option<u64> = None;
    while !stop.is_cancelled() {
        // a batch whose windows have not been sent yet, or wait for the next one
        let newest = *batches.borrow_and_update();
        let Some(v) = newest.filter(|b| done.is_none_or(|d| d < b.version)) else {
            tokio::select! {
                changed = batches.changed() => if changed.is_err() { break },
                () = stop.cancelled() => break,
            }
            continue;
        };
        let req = SampleWindowsRequest {
            count,
            k,
            seed: Some(seeds.next()),
            min_policy_version: Some(v.version),
        };
        let r = tokio::select! {
            r = client.sample_windows(req) => r,
            () = stop.cancelled() => break,
        };
        match r.map(|r| WindowBatch::try_from(r.into_inner())) {
            Ok(Ok(w)) => {
                expected.dims("replay data", w.obs_dim, w.act_dim)?;
                backoff.reset();
                done = Some(v.version);
                tokio::select! {
                    sent = out.send((v.version, w)) => if sent.is_err() { break },
                    () = stop.cancelled() => break,
                }
                continue;
            }
            Ok(Err(e)) => warn!(error = %e, "replay sent malformed held-out windows, asking again"),
            Err(status) => {
                if backoff.attempt() == 0 {
                    info!(version = v.version, reason = %status_chain(&status), "held-out windows not sampled yet, backing off");
                }
            }
        }
        if !backoff.wait(&stop).await {
            break;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seeds_differ_between_streams_and_steps() {
        let mut a = Seeds::new(1, 0);
        let mut b = Seeds::new(1, 1);
        let (a1, a2, b1) = (a.next(), a.next(), b.next());
        assert_ne!(a1, a2);
        assert_ne!(a1, b1);
        assert_eq!(Seeds::new(1, 0).next(), a1);
    }
}
