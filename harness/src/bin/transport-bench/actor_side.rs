//! The actor side of a phase, run in a process of its own (`--role publisher` or
//! `--role grpc-client`): sends the phase's segments over shared memory or as `Insert` calls,
//! as an actor would, and prints its own timings for the parent.
//!
//! Apart from the replay side so that the two ends of every phase are separate processes, as
//! in a deployment, and each file holds one end.

use std::time::{Duration, Instant};

use mscv_harness::segment_bench::{hopper_pool, hopper_segment, percentile};
use mscv_proto::client::{self, BearerToken};
use mscv_proto::v1;
use mscv_replay::shm::SegmentPublisher;

use crate::{Args, Error, channel, unix_ns};

fn p50_p99(v: &mut [u64]) -> String {
    format!(
        "p50 {:.1} us, p99 {:.1} us",
        percentile(v, 0.50) as f64 / 1e3,
        percentile(v, 0.99) as f64 / 1e3
    )
}

/// The actor side over shared memory: sends `segments` segments, back to back or paced at
/// `rate`; in the latency phase each carries its send time (ns since the epoch) in
/// `header.episode`. The "service" phase prints when it started, for the replay service's
/// insert count to be timed against.
pub(crate) fn publisher_main(args: &Args) -> Result<(), Error> {
    let publisher = SegmentPublisher::new(&channel(args))?;
    publisher.wait_for_subscriber(Duration::from_secs(10))?;
    let mut segment = hopper_segment(1);
    let paced = args.phase == "latency";
    let period = Duration::from_secs_f64(1.0 / args.rate);
    let mut send_ns = Vec::with_capacity(args.segments);
    if args.phase == "service" {
        println!("start_ns {}", unix_ns());
    }
    let start = Instant::now();
    for seq in 0..args.segments {
        segment.header.seq = seq as u64;
        if paced {
            // absolute schedule, so that a slow send does not shift every later one
            let due = start + period * seq as u32;
            if let Some(wait) = due.checked_duration_since(Instant::now()) {
                std::thread::sleep(wait);
            }
            segment.header.episode = unix_ns();
        }
        let t = Instant::now();
        publisher.send(&segment)?;
        send_ns.push(t.elapsed().as_nanos() as u64);
    }
    println!(
        "sent {} in {:.2} s; `send` {}",
        args.segments,
        start.elapsed().as_secs_f64(),
        p50_p99(&mut send_ns)
    );
    Ok(())
}

/// The actor side over gRPC, as the actor's insert task does it: `Insert` calls of `batch`
/// segments, each message made from a `Segment` when the stream asks for it. The "throughput"
/// phase sends back to back and reports the total time; the "latency" phase sends one segment
/// per call at `rate` and reports each call's round trip (until replay has stored the segment
/// and answered).
pub(crate) fn grpc_client_main(args: &Args) -> Result<(), Error> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    rt.block_on(async {
        let channel = client::connect(&args.addr).await?;
        let mut replay = client::replay_client(channel, BearerToken::default());
        if let Some(e) = args.compression.encoding() {
            replay = replay.send_compressed(e);
        }
        let pool = match args.content.as_str() {
            "hopper" => hopper_pool(16)?,
            _ => vec![hopper_segment(1)],
        };
        let paced = args.phase == "latency";
        let batch = if paced { 1 } else { args.batch.max(1) };
        let period = Duration::from_secs_f64(1.0 / args.rate);
        let mut call_ns = Vec::new();
        let (mut accepted, mut rejected) = (0u64, 0u64);
        let start = Instant::now();
        let mut seq = 0usize;
        while seq < args.segments {
            let end = (seq + batch).min(args.segments);
            if paced {
                let due = start + period * seq as u32;
                if let Some(wait) = due.checked_duration_since(Instant::now()) {
                    tokio::time::sleep(wait).await;
                }
            }
            let pool = &pool;
            let messages = (seq..end).map(move |s| {
                let mut m = v1::Segment::from(&pool[s % pool.len()]);
                if let Some(h) = m.header.as_mut() {
                    h.seq = s as u64;
                }
                m
            });
            let t = Instant::now();
            let r = replay
                .insert(tokio_stream::iter(messages.collect::<Vec<_>>()))
                .await?
                .into_inner();
            call_ns.push(t.elapsed().as_nanos() as u64);
            accepted += u64::from(r.accepted);
            rejected += u64::from(r.rejected);
            seq = end;
        }
        let elapsed = start.elapsed().as_secs_f64();
        if rejected > 0 {
            return Err(format!("replay refused {rejected} segments").into());
        }
        println!("elapsed_s {elapsed} accepted {accepted}");
        println!(
            "calls {} ns {} {} {}",
            call_ns.len(),
            percentile(&mut call_ns, 0.50),
            percentile(&mut call_ns, 0.99),
            percentile(&mut call_ns, 1.0)
        );
        Ok::<(), Error>(())
    })
}
