//! Segment throughput and latency from an actor to replay, over both transports in one run:
//! iceoryx2 shared memory and the replay service's gRPC `Insert`. Each phase runs between two
//! processes: this one (the replay side: a bare subscriber, or the real replay service on
//! loopback) and this binary started again as the actor side. Writes its results into
//! `docs/bench-transport.md`, between markers, leaving the rest of the file alone.
//!
//! ```text
//! cargo run --release -p mscv-harness --bin transport-bench -- --help
//! ```
//!
//! # Layout
//! This file holds the flags and runs the phases in order. `actor_side` is what the binary
//! does when started again as the actor side; `children` starts and reaps those processes.
//! On the replay side, `phases` measures each phase, `service` runs the real replay service
//! in process, `codec` times the compressions, `results` holds what they measured, and
//! `report` writes the markdown.

mod actor_side;
mod children;
mod codec;
mod phases;
mod report;
mod results;
mod service;

use std::time::{SystemTime, UNIX_EPOCH};

use clap::{Parser, ValueEnum};
use iceoryx2::prelude::{LogLevel, set_log_level};
use mscv_harness::segment_bench::{
    self, cpu_during, cpu_jiffies, hopper_pool, machine, remove_prefix_counter,
};
use mscv_proto::client::Compression;
use mscv_replay::shm::ChannelConfig;

use actor_side::{grpc_client_main, publisher_main};
use codec::codec_costs;
use phases::{
    Sink, grpc_latency, grpc_throughput, service_shm_throughput, shm_latency, shm_throughput,
};
use report::{BEGIN, END, TEMPLATE, report};
use results::Results;

type Error = Box<dyn std::error::Error>;

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Role {
    /// Runs every phase and writes the report.
    Main,
    /// The actor side over shared memory (started by `main`).
    Publisher,
    /// The actor side over gRPC (started by `main`).
    GrpcClient,
}

/// Segment transport benchmark: iceoryx2 shared memory against the replay service's gRPC
/// `Insert`, same segments, same run. Throughput phases send back to back; latency phases are
/// paced. Results go into the markers of `--out`.
#[derive(Debug, Clone, Parser)]
#[command(name = "transport-bench")]
struct Args {
    /// Segments per shared-memory throughput phase.
    #[arg(long, default_value_t = 20_000)]
    segments: usize,
    /// Segments per gRPC throughput phase (also the shared-memory phase into the replay
    /// service). The one-segment-per-call phase sends a fifth of them.
    #[arg(long, default_value_t = 5_000)]
    grpc_segments: usize,
    /// Segments per latency phase.
    #[arg(long, default_value_t = 2_000)]
    latency_segments: usize,
    /// Send rate of the latency phases, segments per second.
    #[arg(long, default_value_t = 500.0)]
    rate: f64,
    /// Subscriber buffer of the bare shared-memory phases (the replay service phase keeps the
    /// service's own setting, which actors must match).
    #[arg(long, default_value_t = ChannelConfig::new("x").subscriber_buffer)]
    subscriber_buffer: usize,
    /// Segments per `Insert` call in the batched gRPC phase (the actor's `insert_batch`).
    #[arg(long, default_value_t = 32)]
    insert_batch: usize,
    /// Segments per compression phase: `Insert` calls of `--insert-batch` real Hopper segments
    /// (stepped by a Gaussian policy) plain, gzip and zstd; 0 skips them.
    #[arg(long, default_value_t = 2_000)]
    compression_segments: usize,
    /// The report to update.
    #[arg(long, default_value = concat!(env!("CARGO_MANIFEST_DIR"), "/../docs/bench-transport.md"))]
    out: String,
    #[arg(long, value_enum, default_value_t = Role::Main, hide = true)]
    role: Role,
    #[arg(long, default_value = "", hide = true)]
    run: String,
    #[arg(long, default_value = "", hide = true)]
    prefix: String,
    #[arg(long, default_value = "", hide = true)]
    phase: String,
    #[arg(long, default_value = "", hide = true)]
    addr: String,
    #[arg(long, default_value_t = 1, hide = true)]
    batch: usize,
    #[arg(long, value_enum, default_value_t = Compression::None, hide = true)]
    compression: Compression,
    /// `wave` (a fixed pattern) or `hopper` (real segments).
    #[arg(long, default_value = "wave", hide = true)]
    content: String,
}

fn channel(args: &Args) -> ChannelConfig {
    let mut config = ChannelConfig::new(args.run.clone());
    // a prefix of its own: the benchmark neither sees nor cleans anybody else's nodes
    config.resource_prefix = Some(args.prefix.clone());
    config.subscriber_buffer = args.subscriber_buffer;
    config
}

fn unix_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

fn main() -> Result<(), Error> {
    set_log_level(LogLevel::Error);
    let mut args = Args::parse();
    let pid = std::process::id();
    match args.role {
        Role::Publisher => return publisher_main(&args),
        Role::GrpcClient => return grpc_client_main(&args),
        Role::Main => {}
    }
    args.run = format!("bench-{pid}");
    args.prefix = format!("iox2_bench{pid}_");
    let machine = machine();
    println!("machine: {machine}");
    let before = cpu_jiffies();
    // the replay process's own runtime: tokio's default, one worker per core
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;

    let mut shm = Vec::new();
    for (name, sink) in [
        (
            "bare subscriber, read in place (`receive_with`)",
            Sink::ReadInPlace,
        ),
        ("bare subscriber, decode (`receive`)", Sink::Decode),
        ("bare subscriber, decode + `Replay::insert`", Sink::Insert),
    ] {
        let t = shm_throughput(&args, sink)?;
        println!(
            "iceoryx2 throughput, {name}: {:.0} segments/s, {:.0} MB/s ({})",
            t.segments_per_s, t.mb_per_s, t.sender
        );
        shm.push((name, t));
    }
    let service_shm = service_shm_throughput(&args, &rt)?;
    println!(
        "iceoryx2 throughput into the replay service: {:.0} segments/s, {:.0} MB/s ({})",
        service_shm.segments_per_s, service_shm.mb_per_s, service_shm.sender
    );
    let mut grpc = Vec::new();
    let n = args.grpc_segments;
    for (name, tag, segments, batch) in [
        (
            format!(
                "calls of {} segments (the actor's default)",
                args.insert_batch
            ),
            "b",
            n,
            args.insert_batch,
        ),
        (format!("one call of all {n} segments"), "all", n, n),
        ("1 segment per call".to_string(), "one", (n / 5).max(1), 1),
    ] {
        let t = grpc_throughput(&args, &rt, tag, segments, batch, None)?;
        println!(
            "gRPC throughput, {name}: {:.0} segments/s, {:.0} MB/s ({})",
            t.segments_per_s, t.mb_per_s, t.sender
        );
        grpc.push((name, t));
    }

    let mut shm_lat = Vec::new();
    for (name, busy) in [
        ("bare subscriber, busy poll (`receive`)", true),
        ("bare subscriber, backoff (`receive_timeout`)", false),
    ] {
        let l = shm_latency(&args, busy)?;
        println!(
            "iceoryx2 latency, {name}: p50 {:.1} us, p99 {:.1} us, max {:.1} us ({})",
            l.p50_us, l.p99_us, l.max_us, l.sender
        );
        shm_lat.push((name, l));
    }
    let grpc_latency = grpc_latency(&args, &rt)?;
    println!(
        "gRPC latency, one-segment Insert round trip: p50 {:.1} us, p99 {:.1} us, max {:.1} us ({})",
        grpc_latency.p50_us, grpc_latency.p99_us, grpc_latency.max_us, grpc_latency.sender
    );
    let mut compression = Vec::new();
    if args.compression_segments > 0 {
        let pool = hopper_pool(16)?;
        for codec in codec_costs(&pool)? {
            let tag = format!("c{}", codec.name);
            let t = grpc_throughput(
                &args,
                &rt,
                &tag,
                args.compression_segments,
                args.insert_batch,
                Some(codec.name),
            )?;
            println!(
                "compression {}: {:.0} bytes per segment, compress {:.1} us, decompress {:.1} us; \
                 Insert {:.0} segments/s",
                codec.name, codec.bytes, codec.compress_us, codec.decompress_us, t.segments_per_s
            );
            compression.push((codec, t));
        }
    }
    remove_prefix_counter(&args.prefix);
    let cpu = cpu_during(before);
    println!("{cpu}");
    let results = Results {
        shm,
        service_shm,
        grpc,
        shm_latency: shm_lat,
        grpc_latency,
        compression,
    };
    segment_bench::write_report(
        &args.out,
        BEGIN,
        END,
        &report(&args, &machine, &cpu, &results),
        TEMPLATE,
    )?;
    Ok(())
}
