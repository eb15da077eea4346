//! The replay side of each phase: shared memory into a bare subscriber (read in place,
//! decoded, inserted into a `Replay`) and into the replay service, and gRPC `Insert` into
//! the service, each for throughput or paced latency.
//!
//! What is timed and how, in one place; the processes, the service and the report around the
//! phases live elsewhere.

use std::time::{Duration, Instant};

use mscv_harness::segment_bench::{ACT, OBS, percentile, remove_prefix_counter};
use mscv_proto::client::Compression;
use mscv_replay::shm::SegmentSubscriber;
use mscv_replay::{Replay, ReplayConfig};
use tokio::runtime::Runtime;

use crate::children::{finish_child, finish_publisher, spawn_publisher, spawn_self};
use crate::results::{Latency, Throughput};
use crate::service::Service;
use crate::{Args, Error, channel, unix_ns};

/// What the bare subscriber does with each segment.
#[derive(Clone, Copy, PartialEq)]
pub(crate) enum Sink {
    /// Reads every value in place (zero copy), decodes nothing.
    ReadInPlace,
    /// Decodes into an owned, validated `Segment`.
    Decode,
    /// Decodes and inserts into a `Replay` (capacity 1M steps, so it also evicts).
    Insert,
}

/// Receives `n` segments as fast as they come on a bare subscriber.
pub(crate) fn shm_throughput(args: &Args, sink: Sink) -> Result<Throughput, Error> {
    let subscriber = SegmentSubscriber::new(&channel(args))?;
    let child = spawn_publisher(args, "throughput", args.segments)?;
    let mut replay = Replay::new(ReplayConfig::new(OBS, ACT))?;
    let mut received = 0;
    let mut first = None;
    let mut checksum = 0.0f32;
    let deadline = Instant::now() + Duration::from_secs(300);
    while received < args.segments {
        if Instant::now() > deadline {
            return Err("throughput phase timed out".into());
        }
        let got = match sink {
            Sink::ReadInPlace => subscriber
                .receive_with(|_, payload| checksum += payload.iter().sum::<f32>())?
                .is_some(),
            Sink::Decode | Sink::Insert => match subscriber.receive()? {
                // one gapless stream; past 1000 segments every insert also evicts the oldest
                Some(segment) if sink == Sink::Insert => replay.insert(segment).map(|_| true)?,
                Some(segment) => {
                    checksum += segment.rewards[0];
                    true
                }
                None => false,
            },
        };
        if !got {
            std::hint::spin_loop();
            continue;
        }
        first.get_or_insert_with(Instant::now);
        received += 1;
    }
    // keeps the reads from being optimized away
    std::hint::black_box(checksum);
    let elapsed = first.map_or(0.0, |t| t.elapsed().as_secs_f64());
    let sender = finish_publisher(child)?;
    // the first arrival starts the clock, so n - 1 intervals were timed
    Ok(Throughput::new(args.segments - 1, elapsed, sender))
}

/// Receives paced segments and measures send-to-decoded latency; `busy` polls without pause,
/// otherwise with `receive_timeout`'s spin-yield-sleep backoff (what the replay service uses).
pub(crate) fn shm_latency(args: &Args, busy: bool) -> Result<Latency, Error> {
    let subscriber = SegmentSubscriber::new(&channel(args))?;
    let child = spawn_publisher(args, "latency", args.latency_segments)?;
    let mut lat = Vec::with_capacity(args.latency_segments);
    let deadline = Instant::now() + Duration::from_secs(300);
    while lat.len() < args.latency_segments {
        if Instant::now() > deadline {
            return Err("latency phase timed out".into());
        }
        let segment = if busy {
            subscriber.receive()?
        } else {
            subscriber.receive_timeout(Duration::from_millis(100))?
        };
        if let Some(s) = segment {
            lat.push(unix_ns().saturating_sub(s.header.episode));
        }
    }
    let sender = finish_publisher(child)?;
    let us = |ns: u64| ns as f64 / 1e3;
    Ok(Latency {
        p50_us: us(percentile(&mut lat, 0.50)),
        p99_us: us(percentile(&mut lat, 0.99)),
        max_us: us(percentile(&mut lat, 1.0)),
        sender,
    })
}

/// Shared memory into the real replay service: the publisher sends back to back, the service's
/// ingest thread validates and stores; timed from the publisher's first send until `Stats`
/// counts every segment accepted (polled every millisecond).
pub(crate) fn service_shm_throughput(args: &Args, rt: &Runtime) -> Result<Throughput, Error> {
    let service = Service::start(rt, "shm")?;
    let n = args.grpc_segments;
    let child = spawn_self(
        "publisher",
        &[
            "--run".into(),
            service.config.run.clone(),
            "--prefix".into(),
            service.config.shm_prefix.clone().unwrap_or_default(),
            "--phase".into(),
            "service".into(),
            "--segments".into(),
            n.to_string(),
            "--subscriber-buffer".into(),
            service
                .config
                .channel_config()
                .subscriber_buffer
                .to_string(),
        ],
    )?;
    let deadline = Instant::now() + Duration::from_secs(300);
    let done_ns = loop {
        let (accepted, rejected) = service.accepted(rt)?;
        if rejected > 0 {
            return Err(format!("replay refused {rejected} segments").into());
        }
        if accepted as usize >= n {
            break unix_ns();
        }
        if Instant::now() > deadline {
            return Err("shared-memory service phase timed out".into());
        }
        std::thread::sleep(Duration::from_millis(1));
    };
    let lines = finish_child(child)?;
    let start_ns: u64 = lines
        .iter()
        .find_map(|l| l.strip_prefix("start_ns ")?.parse().ok())
        .ok_or("publisher did not say when it started")?;
    let sender = lines
        .into_iter()
        .find(|l| l.starts_with("sent "))
        .unwrap_or_default();
    service.stop(rt)?;
    remove_prefix_counter(&format!("iox2_bs{}shm_", std::process::id()));
    Ok(Throughput::new(
        n,
        done_ns.saturating_sub(start_ns) as f64 / 1e9,
        sender,
    ))
}

/// What a gRPC client phase printed.
struct GrpcRun {
    elapsed_s: f64,
    calls: usize,
    p50_ns: u64,
    p99_ns: u64,
    max_ns: u64,
}

fn grpc_run(
    args: &Args,
    rt: &Runtime,
    tag: &str,
    phase: &str,
    segments: usize,
    batch: usize,
    compression: Option<Compression>,
) -> Result<GrpcRun, Error> {
    let service = Service::start(rt, tag)?;
    let mut extra: Vec<String> = match compression {
        Some(c) => vec![
            "--compression".into(),
            c.to_string(),
            "--content".into(),
            "hopper".into(),
        ],
        None => Vec::new(),
    };
    extra.extend([
        "--addr".into(),
        service.addr.clone(),
        "--phase".into(),
        phase.into(),
        "--segments".into(),
        segments.to_string(),
        "--batch".into(),
        batch.to_string(),
        "--rate".into(),
        args.rate.to_string(),
    ]);
    let child = spawn_self("grpc-client", &extra)?;
    let lines = finish_child(child)?;
    let (accepted, _) = service.accepted(rt)?;
    service.stop(rt)?;
    remove_prefix_counter(&format!("iox2_bs{}{tag}_", std::process::id()));
    if accepted as usize != segments {
        return Err(format!("replay holds {accepted} of {segments} segments").into());
    }
    let elapsed_s = lines
        .iter()
        .find_map(|l| {
            l.strip_prefix("elapsed_s ")?
                .split(' ')
                .next()?
                .parse()
                .ok()
        })
        .ok_or("gRPC client printed no time")?;
    let calls: Vec<u64> = lines
        .iter()
        .find_map(|l| l.strip_prefix("calls "))
        .map(|l| {
            l.split(' ')
                .filter(|w| *w != "ns")
                .filter_map(|w| w.parse().ok())
                .collect()
        })
        .unwrap_or_default();
    let [calls, p50_ns, p99_ns, max_ns] = calls[..] else {
        return Err("gRPC client printed no call times".into());
    };
    Ok(GrpcRun {
        elapsed_s,
        calls: calls as usize,
        p50_ns,
        p99_ns,
        max_ns,
    })
}

pub(crate) fn grpc_throughput(
    args: &Args,
    rt: &Runtime,
    tag: &str,
    segments: usize,
    batch: usize,
    compression: Option<Compression>,
) -> Result<Throughput, Error> {
    let r = grpc_run(args, rt, tag, "throughput", segments, batch, compression)?;
    let us = |ns: u64| ns as f64 / 1e3;
    let sender = format!(
        "{} calls in {:.2} s; call p50 {:.1} us, p99 {:.1} us",
        r.calls,
        r.elapsed_s,
        us(r.p50_ns),
        us(r.p99_ns)
    );
    Ok(Throughput::new(segments, r.elapsed_s, sender))
}

pub(crate) fn grpc_latency(args: &Args, rt: &Runtime) -> Result<Latency, Error> {
    let r = grpc_run(args, rt, "lat", "latency", args.latency_segments, 1, None)?;
    let us = |ns: u64| ns as f64 / 1e3;
    Ok(Latency {
        p50_us: us(r.p50_ns),
        p99_us: us(r.p99_ns),
        max_us: us(r.max_ns),
        sender: format!("{} calls in {:.2} s", r.calls, r.elapsed_s),
    })
}
