//! Following a server's stream of versioned snapshots (`WatchPolicy`, `WatchModel`) for as long
//! as the follower runs: one loop for every process, so that each reconnects, backs off, skips
//! what it has and logs the same way.
//!
//! The peer may start later than the follower, restart, or end its stream: the follower opens
//! the stream again with the newest version it has seen (`have_version`), so the server
//! resends nothing older, and a version the handler refused is not asked for again.
//!
//! Opening the stream is the caller's (`mscv_proto::client::open_policies` opens the
//! learner's), so that this loop knows no schema.

use std::future::Future;
use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio::sync::Notify;
use tokio_util::sync::CancellationToken;
use tracing::{info, warn};

use crate::backoff::{Backoff, BackoffConfig, status_chain};

/// A streamed message that names its version (`mscv-proto` implements it for its snapshots).
pub trait Versioned {
    fn version(&self) -> u64;
    /// The publisher's incarnation: a random number it keeps across its own restarts, so that
    /// a publisher that lost its state (and counts from the start again) can be told from an
    /// old message. 0: not known.
    fn incarnation(&self) -> u64 {
        0
    }
}

/// How far past the newest version the next one may be. A publisher counts one a publication
/// (an iteration, a model update); 2^32 of them at one a millisecond take 50 days, so a larger
/// step is a forged or corrupt number, and taking it would make every honest version after it
/// look old.
pub const MAX_VERSION_STEP: u64 = 1 << 32;

/// Why version `v` cannot come after `newest` (none yet: `None`) from the same publisher, if it
/// cannot: the last version, whose successor wraps, or an implausible jump.
pub fn implausible_version(newest: Option<u64>, v: u64) -> Option<String> {
    if v == u64::MAX {
        return Some(format!(
            "version {v} is the largest a u64 holds: the next one would wrap to 0"
        ));
    }
    let newest = newest?;
    (v > newest.saturating_add(MAX_VERSION_STEP)).then(|| {
        format!(
            "version {v} is more than 2^32 past the newest, {newest}: no publisher counts that \
             far at once"
        )
    })
}

/// How a follower names itself in logs and retries.
#[derive(Debug, Clone)]
pub struct Follow {
    /// What the stream carries, e.g. "policy".
    pub what: &'static str,
    /// Who serves it, e.g. the learner's address.
    pub peer: String,
    pub backoff: BackoffConfig,
    /// Failed attempts in a row are logged at the first and then at most this often.
    pub log_every: Duration,
    /// Notified when the follower has reason to think its open stream is dead although it has
    /// not broken (a stalled TCP connection after a network outage only breaks once TCP's
    /// retransmissions or the keepalive give up): the stream is dropped and opened again at once.
    pub redial: Option<Arc<Notify>>,
}

impl Follow {
    pub fn new(what: &'static str, peer: impl Into<String>, backoff: BackoffConfig) -> Self {
        Follow {
            what,
            peer: peer.into(),
            backoff,
            log_every: Duration::from_secs(10),
            redial: None,
        }
    }

    /// The same, re-dialing whenever `redial` is notified.
    pub fn with_redial(mut self, redial: Arc<Notify>) -> Self {
        self.redial = Some(redial);
        self
    }
}

/// Resolves when `redial` is notified; never without one.
async fn redial_asked(redial: &Option<Arc<Notify>>) {
    match redial {
        Some(n) => n.notified().await,
        None => std::future::pending::<()>().await,
    }
}

/// Resolves when `stop` is cancelled; never without one (then nobody can stop the follower but
/// by aborting it).
async fn stopped(stop: &Option<CancellationToken>) {
    match stop {
        Some(token) => token.cancelled().await,
        None => std::future::pending::<()>().await,
    }
}

/// Follows the stream that `open(have_version)` opens, calling `on_message` with every message
/// newer than the newest seen, in order, until `stop` is cancelled (`Ok`) or `on_message` fails
/// (that error: a condition no reconnect can fix). `open` fails with the reason it could not
/// open the stream (peer not reachable, refused); a stream that ends or breaks is opened
/// again after the backoff, which restarts once a message arrives.
pub async fn follow<M, E, O, OF, H, HF>(
    how: &Follow,
    stop: Option<CancellationToken>,
    mut open: O,
    mut on_message: H,
) -> Result<(), E>
where
    M: Versioned,
    O: FnMut(Option<u64>) -> OF,
    OF: Future<Output = Result<tonic::Streaming<M>, String>>,
    H: FnMut(M) -> HF,
    HF: Future<Output = Result<(), E>>,
{
    let mut backoff = Backoff::new(how.backoff);
    let mut have: Option<u64> = None;
    let mut incarnation: u64 = 0;
    let mut logged: Option<Instant> = None;
    loop {
        let opened = tokio::select! {
            biased;
            () = stopped(&stop) => return Ok(()),
            r = open(have) => r,
        };
        let why = match opened {
            Err(why) => why,
            Ok(mut stream) => {
                info!(what = how.what, peer = %how.peer, have_version = ?have, "following");
                let mut redialed = false;
                let why = loop {
                    let next = tokio::select! {
                        biased;
                        () = stopped(&stop) => return Ok(()),
                        () = redial_asked(&how.redial) => {
                            redialed = true;
                            break String::new();
                        }
                        m = stream.message() => m,
                    };
                    match next {
                        Ok(Some(m)) => {
                            backoff.reset();
                            let (version, from) = (m.version(), m.incarnation());
                            // a publisher that lost its state counts from the start again under
                            // a new incarnation: waiting for it to pass the old count would
                            // wait forever
                            let restarted = from != 0 && incarnation != 0 && from != incarnation;
                            if !restarted && have.is_some_and(|h| version <= h) {
                                continue;
                            }
                            let newest = if restarted { None } else { have };
                            if let Some(why) = implausible_version(newest, version) {
                                metrics::counter!("mscv_follow_versions_refused_total", "what" => how.what)
                                    .increment(1);
                                warn!(what = how.what, peer = %how.peer, version, reason = %why, "version refused; keeping the current one");
                                continue;
                            }
                            if restarted {
                                metrics::counter!("mscv_follow_incarnations_total", "what" => how.what)
                                    .increment(1);
                                warn!(
                                    what = how.what,
                                    peer = %how.peer,
                                    version,
                                    had_version = ?have,
                                    incarnation = from,
                                    had_incarnation = incarnation,
                                    "the publisher restarted without its state (a new incarnation): \
                                     following it from its version on"
                                );
                            }
                            // a refused version is not asked for again on reconnect
                            have = Some(version);
                            if from != 0 {
                                incarnation = from;
                            }
                            on_message(m).await?;
                        }
                        Ok(None) => break "stream ended".to_string(),
                        Err(status) => break status_chain(&status),
                    }
                };
                if redialed {
                    info!(what = how.what, peer = %how.peer, "opening the stream again, as asked");
                    continue;
                }
                why
            }
        };
        let delay = backoff.next_delay();
        if backoff.attempt() == 1 || logged.is_none_or(|t| t.elapsed() >= how.log_every) {
            warn!(
                what = how.what,
                peer = %how.peer,
                attempt = backoff.attempt(),
                retry_in_ms = delay.as_millis() as u64,
                error = %why,
                "not following, retrying"
            );
            logged = Some(Instant::now());
        }
        tokio::select! {
            biased;
            () = stopped(&stop) => return Ok(()),
            () = tokio::time::sleep(delay) => {}
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_version_that_wraps_next_or_jumps_past_2_32_is_implausible() {
        assert!(implausible_version(None, u64::MAX).is_some());
        assert!(implausible_version(Some(3), u64::MAX).is_some());
        assert!(implausible_version(None, 1 << 40).is_none());
        assert!(implausible_version(Some(3), 3 + MAX_VERSION_STEP).is_none());
        let why = implausible_version(Some(3), 4 + MAX_VERSION_STEP).unwrap();
        assert!(why.contains(&(4 + MAX_VERSION_STEP).to_string()), "{why}");
        // near the top, the step saturates rather than overflows
        assert!(implausible_version(Some(u64::MAX - 2), u64::MAX - 1).is_none());
    }
}
