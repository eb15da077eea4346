//! `ReplayService` over the shared table.

use std::pin::pin;
use std::sync::Arc;
use std::time::Duration;

use mscv_proto::Error as WireError;
use mscv_proto::v1::replay_service_server::ReplayService;
use mscv_proto::v1::{self, InsertResponse, Rejection};
use mscv_replay::RejectReason;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tokio::time::Instant;
use tonic::{Request, Response, Status, Streaming};
use tracing::{debug, warn};

use crate::error::ServiceError;
use crate::state::Shared;

/// The handlers; cheap to clone, all state is in [`Shared`].
#[derive(Debug, Clone)]
pub(crate) struct ReplayServer {
    shared: Arc<Shared>,
    max_answer_bytes: u64,
}

impl ReplayServer {
    pub fn new(shared: Arc<Shared>, max_answer_bytes: u64) -> Self {
        ReplayServer {
            shared,
            max_answer_bytes,
        }
    }

    /// The size check of a sampling answer of `values` floats (the request's numbers,
    /// saturated, so that a huge request is refused, not a panic). The calls in flight are
    /// bounded before the handler (`lib.rs`, [`mscv_proto::server::InFlight`]).
    fn check_answer_size(&self, values: u64) -> Result<(), Status> {
        let max = self.max_answer_bytes;
        let bytes = values.saturating_mul(4);
        if bytes > max {
            metrics::counter!("mscv_replay_sampling_refused_total", "reason" => "too_large")
                .increment(1);
            return Err(ServiceError::from(WireError::Invalid {
                field: "count",
                reason: format!(
                    "the answer would take {bytes} bytes, more than replay's \
                     sampling.max_answer_bytes ({max}); ask for fewer in several calls"
                ),
            })
            .into());
        }
        Ok(())
    }

    /// Waits (asleep) until `version` is announced, up to the hold time, for the same reason as
    /// the shared-memory path holds segments (see `ingest`); whether it was announced in time.
    async fn wait_for_version(&self, version: u64) -> bool {
        let mut rx = self.shared.version.subscribe();
        matches!(
            tokio::time::timeout(self.shared.future_hold, rx.wait_for(|&v| v >= version)).await,
            Ok(Ok(_))
        )
    }
}

/// The table's steps per policy version, as `Stats` reports them.
pub fn version_steps(s: &mscv_replay::ReplayStats) -> Vec<v1::VersionSteps> {
    s.versions
        .iter()
        .map(|(&policy_version, v)| v1::VersionSteps {
            policy_version,
            segments: v.segments as u64,
            steps: v.steps as u64,
        })
        .collect()
}

/// The wire's name for a reason: `RejectCode` names the same nine, in the same words.
fn reject_code(r: RejectReason) -> v1::RejectCode {
    use v1::RejectCode as C;
    match r {
        RejectReason::Malformed => C::Malformed,
        RejectReason::DimMismatch => C::DimMismatch,
        RejectReason::TooLong => C::TooLong,
        RejectReason::FutureVersion => C::FutureVersion,
        RejectReason::StaleVersion => C::StaleVersion,
        RejectReason::Duplicate => C::Duplicate,
        RejectReason::OutOfOrder => C::OutOfOrder,
        RejectReason::Undecodable => C::Undecodable,
        RejectReason::OutOfBounds => C::OutOfBounds,
        RejectReason::SeqJump => C::SeqJump,
    }
}

/// The deadline a client set with `grpc-timeout` (`<digits><unit>`, gRPC over HTTP/2 spec).
fn grpc_timeout<T>(request: &Request<T>) -> Option<Duration> {
    mscv_proto::server::call_timeout(request.metadata())
}

/// How much earlier than the client's deadline we answer: tonic cancels the call at the deadline
/// itself, and a client should rather see UNAVAILABLE with the ready count. A tenth of the
/// timeout, within [20 ms, 500 ms], leaves room for a loaded machine's scheduling delays.
fn deadline_margin(timeout: Duration) -> Duration {
    (timeout / 10).clamp(Duration::from_millis(20), Duration::from_millis(500))
}

fn seeded(seed: Option<u64>) -> ChaCha8Rng {
    match seed {
        Some(s) => ChaCha8Rng::seed_from_u64(s),
        None => ChaCha8Rng::from_rng(&mut rand::rng()),
    }
}

/// What a sample found nothing in: every step, or the steps of a version and newer.
fn since(min_version: u64) -> String {
    if min_version == 0 {
        String::new()
    } else {
        format!(" of policy version {min_version} or newer")
    }
}

/// Refuses a sample whose answer could not be sent.
#[tonic::async_trait]
impl ReplayService for ReplayServer {
    async fn insert(
        &self,
        request: Request<Streaming<v1::Segment>>,
    ) -> Result<Response<InsertResponse>, Status> {
        let caller = mscv_proto::server::Caller::of(&request);
        let mut stream = request.into_inner();
        let mut response = InsertResponse::default();
        let mut index = 0u32;
        let mut gave_up: Option<u64> = None;
        while let Some(message) = stream.message().await? {
            let (actor_id, env_index, seq) = message
                .header
                .as_ref()
                .map_or((0, 0, 0), |h| (h.actor_id, h.env_index, h.seq));
            // before anything of the segment is looked at: a token names the actors it speaks
            // for, and another actor's streams are not its to touch (no count, no sequence)
            if !caller.may_act_as(actor_id) {
                metrics::counter!("mscv_replay_insert_forbidden_total").increment(1);
                let allowed = caller
                    .actor_ids
                    .map_or_else(|| "none".to_string(), |ids| ids.to_string());
                warn!(
                    actor_id,
                    allowed, "refusing an insert under another actor's id"
                );
                return Err(Status::permission_denied(format!(
                    "segment {index} names actor id {actor_id}, which this token may not insert \
                     under (its actor ids: {allowed}); {} segments of this call were stored \
                     before it",
                    response.accepted
                )));
            }
            let rejection = |code: RejectReason, reason: String| Rejection {
                index,
                actor_id,
                env_index,
                seq,
                reason,
                code: reject_code(code) as i32,
            };
            match mscv_proto::convert::segment_unvalidated(message) {
                Err(e) => {
                    self.shared.table().replay.count_undecodable();
                    response
                        .rejections
                        .push(rejection(RejectReason::Undecodable, e.to_string()));
                }
                Ok(segment) => {
                    let version = segment.header.policy_version;
                    // one wait per call and version: a client acting with a version the learner
                    // never announces must not hold every segment of the call for the full time
                    let announced = *self.shared.version.borrow();
                    if version > announced
                        && gave_up.is_none_or(|v| version < v)
                        && !self.wait_for_version(version).await
                    {
                        gave_up = Some(version);
                    }
                    match self.shared.insert(segment) {
                        Ok(()) => response.accepted += 1,
                        Err(r) => {
                            debug!(reason = r.reason.as_str(), detail = %r.detail, "segment rejected");
                            response
                                .rejections
                                .push(rejection(r.reason, format!("{}: {}", r.reason, r.detail)));
                        }
                    }
                }
            }
            index = index.saturating_add(1);
        }
        response.rejected = response.rejections.len() as u32;
        Ok(Response::new(response))
    }

    async fn get_batch(
        &self,
        request: Request<v1::GetBatchRequest>,
    ) -> Result<Response<v1::Batch>, Status> {
        let header_timeout = grpc_timeout(&request).map(|t| t.saturating_sub(deadline_margin(t)));
        let r = request.into_inner();
        if r.steps == 0 {
            return Err(ServiceError::from(WireError::Invalid {
                field: "steps",
                reason: "must be at least 1".into(),
            })
            .into());
        }
        let wait = match (
            r.timeout_ms.map(|ms| Duration::from_millis(ms.into())),
            header_timeout,
        ) {
            (Some(a), Some(b)) => Some(a.min(b)),
            (a, b) => a.or(b),
        };
        let deadline = wait.map(|w| Instant::now() + w);
        let (version, steps) = (r.policy_version, r.steps as usize);
        let closing = &self.shared.closing;
        let mut announced = self.shared.version.subscribe();
        loop {
            // registered before looking, so an insert between the look and the wait still wakes us
            let mut inserted = pin!(self.shared.inserted.notified());
            inserted.as_mut().enable();
            let ready = {
                let mut table = self.shared.table();
                let newest = table.replay.latest_version();
                if version.saturating_add(self.shared.max_staleness) < newest {
                    return Err(ServiceError::from(WireError::Stale {
                        what: "policy",
                        version,
                        newest,
                    })
                    .into());
                }
                if let Some(batch) = table.replay.take_batch(version, steps) {
                    drop(table);
                    return Ok(Response::new(batch.into()));
                }
                table.replay.unused_steps(version)
            };
            if closing.is_cancelled() {
                return Err(ServiceError::from(WireError::ShuttingDown).into());
            }
            let not_ready = || -> Status {
                ServiceError::from(WireError::NotReady(format!(
                    "{ready} of {steps} steps of policy version {version} ready"
                )))
                .into()
            };
            let expired = async {
                match deadline {
                    Some(d) => tokio::time::sleep_until(d).await,
                    None => std::future::pending().await,
                }
            };
            self.shared
                .batch_waits
                .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            tokio::select! {
                () = inserted => {}
                _ = announced.changed() => {}
                () = closing.cancelled() => {}
                () = expired => return Err(not_ready()),
            }
        }
    }

    async fn sample_windows(
        &self,
        request: Request<v1::SampleWindowsRequest>,
    ) -> Result<Response<v1::WindowBatch>, Status> {
        let r = request.get_ref();
        let min_version = r.min_policy_version.unwrap_or(0);
        if r.k == 0 || r.count == 0 {
            return Err(ServiceError::from(WireError::Invalid {
                field: if r.k == 0 { "k" } else { "count" },
                reason: "must be at least 1".into(),
            })
            .into());
        }
        let (k, count) = (r.k as usize, r.count as u64);
        let obs_dim = self.shared.table().replay.config().obs_dim as u64;
        self.check_answer_size(
            count
                .saturating_mul(k as u64 + 1)
                .saturating_mul(obs_dim + 8),
        )?;
        let mut rng = seeded(r.seed);
        let windows = {
            let mut table = self.shared.table();
            if let Some(why) = table.sample_refusal(count) {
                return Err(ServiceError::from(WireError::NotReady(why)).into());
            }
            let w = table
                .replay
                .sample_windows_since(k, count as usize, min_version, &mut rng);
            if w.is_some() {
                table.limiter.record_sample(count);
            } else {
                table.samples_refused += 1;
            }
            w
        };
        match windows {
            Some(w) => Ok(Response::new(w.into())),
            None => Err(ServiceError::from(WireError::NotReady(format!(
                "no window of {k} steps{} stored yet",
                since(min_version)
            )))
            .into()),
        }
    }

    async fn sample_transitions(
        &self,
        request: Request<v1::SampleTransitionsRequest>,
    ) -> Result<Response<v1::TransitionBatch>, Status> {
        let r = request.get_ref();
        let min_version = r.min_policy_version.unwrap_or(0);
        if r.count == 0 {
            return Err(ServiceError::from(WireError::Invalid {
                field: "count",
                reason: "must be at least 1".into(),
            })
            .into());
        }
        let count = r.count as u64;
        let obs_dim = self.shared.table().replay.config().obs_dim as u64;
        self.check_answer_size(count.saturating_mul(2 * obs_dim + 16))?;
        let mut rng = seeded(r.seed);
        let transitions = {
            let mut table = self.shared.table();
            if let Some(why) = table.sample_refusal(count) {
                return Err(ServiceError::from(WireError::NotReady(why)).into());
            }
            let t = table
                .replay
                .sample_transitions_since(count as usize, min_version, &mut rng);
            if t.is_some() {
                table.limiter.record_sample(count);
            } else {
                table.samples_refused += 1;
            }
            t
        };
        match transitions {
            Some(t) => Ok(Response::new(t.into())),
            None => Err(ServiceError::from(WireError::NotReady(format!(
                "replay holds no step{} yet",
                since(min_version)
            )))
            .into()),
        }
    }

    async fn stats(
        &self,
        _: Request<v1::ReplayStatsRequest>,
    ) -> Result<Response<v1::ReplayStats>, Status> {
        let (s, samples_refused, latest_policy_version, held_segments, actors) = {
            let table = self.shared.table();
            (
                table.replay.stats(),
                table.samples_refused,
                table.replay.latest_version(),
                table.held_segments,
                table.actors.clone(),
            )
        };
        Ok(Response::new(v1::ReplayStats {
            segments: s.segments as u64,
            steps: s.steps as u64,
            accepted_segments: s.inserts,
            rejected_segments: s.total_rejects(),
            rejected_by_reason: s
                .rejects
                .iter()
                .map(|(r, &n)| (r.as_str().to_string(), n))
                .collect(),
            lost_segments: s.lost_segments,
            // the table does not count the episode ends it retains
            episodes: 0,
            versions: version_steps(&s),
            uptime_ms: self.shared.started.elapsed().as_millis() as u64,
            samples_refused,
            latest_policy_version,
            held_segments,
            batch_waits: self
                .shared
                .batch_waits
                .load(std::sync::atomic::Ordering::Relaxed),
            actors: actors
                .iter()
                .map(|(&actor_id, c)| v1::ActorCounts {
                    actor_id,
                    transport: c.via.as_str().to_string(),
                    segments: c.segments,
                    steps: c.steps,
                    last_insert_unix_ms: c.last_unix_ms,
                    stale_segments: c.stale,
                    echoed_segments: c.echoes,
                    refused_segments: c.refused,
                })
                .collect(),
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_reject_code_is_named_as_its_stats_key() {
        for r in RejectReason::ALL {
            let wire = reject_code(r).as_str_name();
            assert_eq!(wire, format!("REJECT_CODE_{}", r.as_str().to_uppercase()));
        }
    }

    #[test]
    fn grpc_timeouts_parse_in_every_unit() {
        let with = |v: &'static str| {
            let mut r = Request::new(());
            r.metadata_mut().insert("grpc-timeout", v.parse().unwrap());
            grpc_timeout(&r)
        };
        assert_eq!(with("5S"), Some(Duration::from_secs(5)));
        assert_eq!(with("250m"), Some(Duration::from_millis(250)));
        assert_eq!(with("2M"), Some(Duration::from_secs(120)));
        assert_eq!(with("7u"), Some(Duration::from_micros(7)));
        assert_eq!(with("x"), None);
        assert_eq!(with("10q"), None);
        assert_eq!(grpc_timeout(&Request::new(())), None);
    }

    #[test]
    fn a_segment_without_header_or_with_a_nan_return_is_undecodable() {
        assert!(matches!(
            mscv_proto::convert::segment_unvalidated(v1::Segment::default()),
            Err(WireError::MissingField("header"))
        ));
        let m = v1::Segment {
            header: Some(v1::SegmentHeader {
                episode_return: f64::NAN,
                ..Default::default()
            }),
            ..Default::default()
        };
        assert!(matches!(
            mscv_proto::convert::segment_unvalidated(m),
            Err(WireError::Data(_))
        ));
    }
}
