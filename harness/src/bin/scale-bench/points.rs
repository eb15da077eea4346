//! One point of the synthetic phase: a fresh replay service and load generator for one
//! transport and N, the measured window's rates, CPU and latency, and the check that replay
//! took exactly what every stream sent.
//!
//! Separate from the real-actor runs: the load here is synthetic and fully accounted for, so
//! the check is per stream and exact.

use std::time::Duration;

use mscv_proto::v1;
use serde_json::Value;

use crate::procs::{Ctx, Proc, ReplayProc, TlsSide, sample};
use crate::{Error, Transport};

/// One measured point of the synthetic phase.
#[derive(Debug, Clone)]
pub(crate) struct Point {
    pub(crate) transport: Transport,
    pub(crate) n: usize,
    pub(crate) offered: f64,
    pub(crate) sent: f64,
    pub(crate) accepted: f64,
    pub(crate) replay_cores: f64,
    pub(crate) replay_us_per_segment: f64,
    pub(crate) load_cores: f64,
    pub(crate) p50_ms: f64,
    pub(crate) p99_ms: f64,
    pub(crate) max_ms: f64,
    pub(crate) stalled: u64,
    /// Accepted == sent per stream, nothing rejected, no sequence gap; or what was wrong.
    pub(crate) check: Result<u64, String>,
}

pub(crate) fn run_point(
    ctx: &Ctx,
    transport: Transport,
    n: usize,
    idx: usize,
) -> Result<Point, Error> {
    let a = &ctx.args;
    let run = format!("scale-{}-{idx}", ctx.pid);
    let mut extra = ctx.common(&run);
    extra.extend(["--streams".into(), n.to_string()]);
    let (replay, mut load) = match transport {
        Transport::Shm => {
            // the load generator creates the channel (with room for N publishers) first
            let mut load = Proc::spawn(
                "load generator",
                ctx.role("load-shm", &extra, TlsSide::Off)?,
            )?;
            load.expect("ready", Duration::from_secs(120))?;
            (ReplayProc::start(ctx, &run, false, "")?, load)
        }
        Transport::Grpc | Transport::GrpcTls => {
            let replay = ReplayProc::start(ctx, &run, transport.tls(), &a.token)?;
            extra.extend([
                "--addr".into(),
                replay.addr.clone(),
                "--token".into(),
                a.token.clone(),
            ]);
            let side = if transport.tls() {
                TlsSide::Client
            } else {
                TlsSide::Off
            };
            let mut load = Proc::spawn("load generator", ctx.role("load-grpc", &extra, side)?)?;
            load.expect("ready", Duration::from_secs(120))?;
            (replay, load)
        }
    };
    let pids = [load.pid()];
    let window = Duration::from_secs_f64(a.warmup + a.seconds);
    load.expect("start", window + Duration::from_secs(60))?;
    let s0 = sample(ctx, &replay, &pids)?;
    load.expect("stop", window + Duration::from_secs(60))?;
    let s1 = sample(ctx, &replay, &pids)?;
    let result: Value = serde_json::from_str(&load.expect("result ", Duration::from_secs(300))?)?;
    let sent: Vec<u64> = result["sent"]
        .as_array()
        .map(|v| v.iter().filter_map(Value::as_u64).collect())
        .unwrap_or_default();
    let total: u64 = sent.iter().sum();
    // drained: replay has taken every segment sent
    let stats = replay.wait_for(&ctx.rt, Duration::from_secs(60), |s| {
        s.accepted_segments + s.rejected_segments >= total
    })?;
    let check = check_streams(&stats, &sent, result["error"].as_str());
    load.stop(Duration::from_secs(30))?;
    replay.stop()?;
    let secs = s1.at.duration_since(s0.at).as_secs_f64().max(1e-9);
    let accepted = (s1.accepted - s0.accepted) as f64;
    let ms = |k: &str| result[k].as_u64().unwrap_or(0) as f64 / 1e6;
    Ok(Point {
        transport,
        n,
        offered: n as f64 * a.rate,
        sent: result["window_sent"].as_u64().unwrap_or(0) as f64 / a.seconds,
        accepted: accepted / secs,
        replay_cores: (s1.replay_cpu - s0.replay_cpu) / secs,
        replay_us_per_segment: if accepted > 0.0 {
            (s1.replay_cpu - s0.replay_cpu) * 1e6 / accepted
        } else {
            0.0
        },
        load_cores: (s1.load_cpu - s0.load_cpu) / secs,
        p50_ms: ms("p50_ns"),
        p99_ms: ms("p99_ns"),
        max_ms: ms("max_ns"),
        stalled: result["stalled"].as_u64().unwrap_or(0),
        check,
    })
}

/// Replay accepted exactly what each stream sent (actor id i + 1), rejected nothing and saw no
/// sequence gap: no segment lost, none duplicated. Ok: the segments checked.
fn check_streams(s: &v1::ReplayStats, sent: &[u64], error: Option<&str>) -> Result<u64, String> {
    if let Some(e) = error {
        return Err(format!("load generator: {e}"));
    }
    let total: u64 = sent.iter().sum();
    let mut wrong = Vec::new();
    if s.accepted_segments != total {
        wrong.push(format!("accepted {} of {total} sent", s.accepted_segments));
    }
    if s.rejected_segments > 0 {
        wrong.push(format!(
            "{} rejected ({:?})",
            s.rejected_segments, s.rejected_by_reason
        ));
    }
    if s.lost_segments > 0 {
        wrong.push(format!("{} lost (sequence gaps)", s.lost_segments));
    }
    let mut per_stream = 0;
    for (i, &n) in sent.iter().enumerate() {
        let got = s
            .actors
            .iter()
            .find(|a| a.actor_id == i as u32 + 1)
            .map_or(0, |a| a.segments);
        if got != n {
            per_stream += 1;
        }
    }
    if per_stream > 0 {
        wrong.push(format!(
            "{per_stream} streams with counts unlike what they sent"
        ));
    }
    if wrong.is_empty() {
        Ok(total)
    } else {
        Err(wrong.join("; "))
    }
}
