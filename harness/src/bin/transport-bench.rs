//! Segment throughput and latency from an actor to replay, over both transports in one run:
//! iceoryx2 shared memory and the replay service's gRPC `Insert`. Each phase runs between two
//! processes: this one (the replay side: a bare subscriber, or the real replay service on
//! loopback) and this binary started again as the actor side. Writes its results into
//! `docs/bench-transport.md`, between markers, leaving the rest of the file alone.
//!
//! ```text
//! cargo run --release -p mscv-harness --bin transport-bench -- --help
//! ```

use std::fmt::Write as _;
use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use clap::{Parser, ValueEnum};
use iceoryx2::prelude::{LogLevel, set_log_level};
use mscv_harness::segment_bench::{
    ACT, OBS, STEPS, cpu_during, cpu_jiffies, hopper_pool, hopper_segment, machine, percentile,
    remove_prefix_counter, segment_bytes,
};
use mscv_proto::client::{self, BearerToken, Compression};
use mscv_proto::v1;
use mscv_replay::shm::{ChannelConfig, SegmentPublisher, SegmentSubscriber};
use mscv_replay::{Replay, ReplayConfig};
use mscv_replay_service::ServiceConfig;
use mscv_types::Segment;
use tokio::runtime::Runtime;

const BEGIN: &str = "<!-- transport-bench:begin -->";
const END: &str = "<!-- transport-bench:end -->";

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

/// One codec on the real segments, measured in this process: encoded bytes, and the time to
/// compress and decompress one segment's message at the level tonic uses.
struct Codec {
    name: Compression,
    bytes: f64,
    compress_us: f64,
    decompress_us: f64,
}

fn codec_costs(pool: &[Segment]) -> Result<Vec<Codec>, Error> {
    use prost::Message;
    use std::io::{Read, Write};
    let messages: Vec<Vec<u8>> = pool
        .iter()
        .map(|s| v1::Segment::from(s).encode_to_vec())
        .collect();
    let plain = messages.iter().map(Vec::len).sum::<usize>() as f64 / messages.len() as f64;
    let mut out = vec![Codec {
        name: Compression::None,
        bytes: plain,
        compress_us: 0.0,
        decompress_us: 0.0,
    }];
    for name in [Compression::Gzip, Compression::Zstd] {
        let compress = |m: &[u8]| -> std::io::Result<Vec<u8>> {
            match name {
                // tonic's levels: gzip 6, zstd's default (3)
                Compression::Gzip => {
                    let mut e =
                        flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::new(6));
                    e.write_all(m)?;
                    e.finish()
                }
                _ => zstd::encode_all(m, zstd::DEFAULT_COMPRESSION_LEVEL),
            }
        };
        let decompress = |c: &[u8]| -> std::io::Result<Vec<u8>> {
            match name {
                Compression::Gzip => {
                    let mut v = Vec::new();
                    flate2::read::GzDecoder::new(c).read_to_end(&mut v)?;
                    Ok(v)
                }
                _ => zstd::decode_all(c),
            }
        };
        let (mut bytes, mut n, mut c_ns, mut d_ns) = (0usize, 0usize, 0u128, 0u128);
        let start = Instant::now();
        while n < messages.len() || start.elapsed() < Duration::from_millis(300) {
            let m = &messages[n % messages.len()];
            let t = Instant::now();
            let c = compress(m)?;
            c_ns += t.elapsed().as_nanos();
            let t = Instant::now();
            let d = decompress(&c)?;
            d_ns += t.elapsed().as_nanos();
            if d != *m {
                return Err(format!("{name} did not round-trip").into());
            }
            bytes += c.len();
            n += 1;
        }
        out.push(Codec {
            name,
            bytes: bytes as f64 / n as f64,
            compress_us: c_ns as f64 / n as f64 / 1e3,
            decompress_us: d_ns as f64 / n as f64 / 1e3,
        });
    }
    Ok(out)
}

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
fn publisher_main(args: &Args) -> Result<(), Error> {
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
fn grpc_client_main(args: &Args) -> Result<(), Error> {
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

/// Starts an actor-side process of this binary with `role` and `extra` flags.
fn spawn_self(role: &str, extra: &[String]) -> Result<std::process::Child, Error> {
    Ok(Command::new(std::env::current_exe()?)
        .args(["--role", role])
        .args(extra)
        .stdout(Stdio::piped())
        .spawn()?)
}

fn spawn_publisher(
    args: &Args,
    phase: &str,
    segments: usize,
) -> Result<std::process::Child, Error> {
    spawn_self(
        "publisher",
        &[
            "--run".into(),
            args.run.clone(),
            "--prefix".into(),
            args.prefix.clone(),
            "--phase".into(),
            phase.into(),
            "--segments".into(),
            segments.to_string(),
            "--rate".into(),
            args.rate.to_string(),
            "--subscriber-buffer".into(),
            args.subscriber_buffer.to_string(),
        ],
    )
}

/// Waits for an actor-side process and returns its stdout lines.
fn finish_child(mut child: std::process::Child) -> Result<Vec<String>, Error> {
    let stdout = child.stdout.take().ok_or("no child stdout")?;
    let lines: Vec<String> = BufReader::new(stdout)
        .lines()
        .map_while(Result::ok)
        .collect();
    let status = child.wait()?;
    if !status.success() {
        return Err(format!("actor-side process failed: {status}").into());
    }
    Ok(lines)
}

fn finish_publisher(child: std::process::Child) -> Result<String, Error> {
    Ok(finish_child(child)?
        .into_iter()
        .find(|l| l.starts_with("sent "))
        .unwrap_or_default())
}

struct Throughput {
    segments_per_s: f64,
    mb_per_s: f64,
    sender: String,
}

impl Throughput {
    fn new(segments: usize, seconds: f64, sender: String) -> Self {
        let segments_per_s = segments as f64 / seconds;
        Throughput {
            segments_per_s,
            mb_per_s: segments_per_s * segment_bytes() as f64 / 1e6,
            sender,
        }
    }
}

/// What the bare subscriber does with each segment.
#[derive(Clone, Copy, PartialEq)]
enum Sink {
    /// Reads every value in place (zero copy), decodes nothing.
    ReadInPlace,
    /// Decodes into an owned, validated `Segment`.
    Decode,
    /// Decodes and inserts into a `Replay` (capacity 1M steps, so it also evicts).
    Insert,
}

/// Receives `n` segments as fast as they come on a bare subscriber.
fn shm_throughput(args: &Args, sink: Sink) -> Result<Throughput, Error> {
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

struct Latency {
    p50_us: f64,
    p99_us: f64,
    max_us: f64,
    sender: String,
}

/// Receives paced segments and measures send-to-decoded latency; `busy` polls without pause,
/// otherwise with `receive_timeout`'s spin-yield-sleep backoff (what the replay service uses).
fn shm_latency(args: &Args, busy: bool) -> Result<Latency, Error> {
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

/// The real replay service on 127.0.0.1:0 in this process, with a run and iceoryx2 prefix of its
/// own and no learner (so only policy version 0 exists, which every benchmark segment carries).
struct Service {
    config: ServiceConfig,
    addr: String,
    client: client::ReplayClient,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    task: tokio::task::JoinHandle<Result<(), mscv_replay_service::ServiceError>>,
}

impl Service {
    fn start(rt: &Runtime, tag: &str) -> Result<Service, Error> {
        let pid = std::process::id();
        let config = ServiceConfig {
            run: format!("bench-{tag}-{pid}"),
            shm_prefix: Some(format!("iox2_bs{pid}{tag}_")),
            learner_addr: String::new(),
            stats_interval_secs: 3600,
            ..Default::default()
        };
        let listener = rt.block_on(tokio::net::TcpListener::bind("127.0.0.1:0"))?;
        let addr = listener.local_addr()?.to_string();
        let (tx, rx) = tokio::sync::oneshot::channel();
        let task = rt.spawn(mscv_replay_service::run(config.clone(), listener, async {
            let _ = rx.await;
        }));
        // the service subscribes before it serves: an answer means both are up
        let mut tries = 0;
        let client = loop {
            let answered = rt.block_on(async {
                let channel = client::connect(&addr).await.ok()?;
                let mut c = client::replay_client(channel, BearerToken::default());
                c.stats(v1::ReplayStatsRequest {}).await.ok()?;
                Some(c)
            });
            if let Some(c) = answered {
                break c;
            }
            tries += 1;
            if tries > 200 {
                return Err("replay service did not come up".into());
            }
            std::thread::sleep(Duration::from_millis(25));
        };
        Ok(Service {
            config,
            addr,
            client,
            stop: Some(tx),
            task,
        })
    }

    /// Segments accepted and rejected so far, over the one connection kept for it.
    fn accepted(&self, rt: &Runtime) -> Result<(u64, u64), Error> {
        let mut c = self.client.clone();
        let s = rt
            .block_on(c.stats(v1::ReplayStatsRequest {}))?
            .into_inner();
        Ok((s.accepted_segments, s.rejected_segments))
    }

    fn stop(mut self, rt: &Runtime) -> Result<(), Error> {
        if let Some(tx) = self.stop.take() {
            let _ = tx.send(());
        }
        rt.block_on(async {
            match tokio::time::timeout(Duration::from_secs(10), self.task).await {
                Ok(Ok(r)) => r.map_err(Error::from),
                Ok(Err(e)) => Err(e.into()),
                Err(_) => Err("replay service did not stop".into()),
            }
        })
    }
}

/// Shared memory into the real replay service: the publisher sends back to back, the service's
/// ingest thread validates and stores; timed from the publisher's first send until `Stats`
/// counts every segment accepted (polled every millisecond).
fn service_shm_throughput(args: &Args, rt: &Runtime) -> Result<Throughput, Error> {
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

fn grpc_throughput(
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

fn grpc_latency(args: &Args, rt: &Runtime) -> Result<Latency, Error> {
    let r = grpc_run(args, rt, "lat", "latency", args.latency_segments, 1, None)?;
    let us = |ns: u64| ns as f64 / 1e3;
    Ok(Latency {
        p50_us: us(r.p50_ns),
        p99_us: us(r.p99_ns),
        max_us: us(r.max_ns),
        sender: format!("{} calls in {:.2} s", r.calls, r.elapsed_s),
    })
}

struct Results {
    shm: Vec<(&'static str, Throughput)>,
    service_shm: Throughput,
    grpc: Vec<(String, Throughput)>,
    shm_latency: Vec<(&'static str, Latency)>,
    grpc_latency: Latency,
    /// Per codec: its sizes and costs, and `Insert` into the service with it.
    compression: Vec<(Codec, Throughput)>,
}

fn command(args: &Args) -> String {
    format!(
        "cargo run{} -p mscv-harness --bin transport-bench -- --segments {} \
         --grpc-segments {} --latency-segments {} --rate {} --subscriber-buffer {} \
         --insert-batch {} --compression-segments {}",
        // the dev profile is optimized too, so the report must say which one ran
        if cfg!(debug_assertions) {
            ""
        } else {
            " --release"
        },
        args.segments,
        args.grpc_segments,
        args.latency_segments,
        args.rate,
        args.subscriber_buffer,
        args.insert_batch,
        args.compression_segments
    )
}

fn report(args: &Args, machine: &str, cpu: &str, r: &Results) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "{BEGIN}");
    let _ = writeln!(
        s,
        "Written by the benchmark itself; edit outside the markers.\n\n\
         - command: `{}`\n\
         - machine: {machine}\n\
         - {cpu}\n\
         - segment: {STEPS} steps, obs {OBS}, act {ACT}: {} bytes (72-byte header + {} `f32`); \
         MB/s counts these bytes on both transports\n\
         - every phase runs between two processes: the actor side is this binary started again; \
         the replay side is a bare iceoryx2 subscriber in this process, or the real replay \
         service (`mscv_replay_service::run`, iceoryx2 ingest thread and gRPC server, on \
         127.0.0.1) in this process\n\
         - the load average and CPU use show how busy the machine was: on a loaded machine the \
         tails measure the scheduler more than the transport\n",
        command(args),
        segment_bytes(),
        Segment::payload_len_for(STEPS, OBS, ACT),
    );
    let shm_insert = &r.shm[r.shm.len() - 1].1;
    let grpc_batched = &r.grpc[0].1;
    let (best_name, grpc_best) = r
        .grpc
        .iter()
        .max_by(|a, b| a.1.segments_per_s.total_cmp(&b.1.segments_per_s))
        .map(|(n, t)| (n.as_str(), t))
        .unwrap_or((r.grpc[0].0.as_str(), grpc_batched));
    let shm_backoff = &r.shm_latency[r.shm_latency.len() - 1].1;
    let ratio = |a: f64, b: f64| format!("{:.1}x", a / b);
    let _ = writeln!(
        s,
        "### Shared memory against gRPC, same run\n\n\
         | measure | shared memory | gRPC `Insert` | shared memory / gRPC |\n|---|---:|---:|---:|\n\
         | segments/s into the replay service (gRPC: calls of {}, as actors send) | {:.0} | {:.0} | {} |",
        args.insert_batch,
        r.service_shm.segments_per_s,
        grpc_batched.segments_per_s,
        ratio(r.service_shm.segments_per_s, grpc_batched.segments_per_s),
    );
    if !std::ptr::eq(grpc_best, grpc_batched) {
        let _ = writeln!(
            s,
            "| segments/s into the replay service (gRPC: its fastest row, {best_name}) | {:.0} | {:.0} | {} |",
            r.service_shm.segments_per_s,
            grpc_best.segments_per_s,
            ratio(r.service_shm.segments_per_s, grpc_best.segments_per_s),
        );
    }
    let _ = writeln!(
        s,
        "| segments/s, shared memory into a bare `Replay` (no service) | {:.0} | {:.0} | {} |\n\
         | latency p50, us (last column: gRPC / shared memory) | {:.1} | {:.1} | {} |\n\
         | latency p99, us (last column: gRPC / shared memory) | {:.1} | {:.1} | {} |\n\n\
         Latency compares the backoff receiver (one way, what the replay service uses) with a \
         one-segment `Insert` call (round trip: sent, decoded, stored, answered).\n",
        shm_insert.segments_per_s,
        grpc_batched.segments_per_s,
        ratio(shm_insert.segments_per_s, grpc_batched.segments_per_s),
        shm_backoff.p50_us,
        r.grpc_latency.p50_us,
        ratio(r.grpc_latency.p50_us, shm_backoff.p50_us),
        shm_backoff.p99_us,
        r.grpc_latency.p99_us,
        ratio(r.grpc_latency.p99_us, shm_backoff.p99_us),
    );
    let _ = writeln!(
        s,
        "### Throughput, senders back to back\n\n\
         | transport | receiver | segments | segments/s | MB/s | sender |\n\
         |---|---|---:|---:|---:|---|"
    );
    for (name, t) in &r.shm {
        let _ = writeln!(
            s,
            "| iceoryx2 | {name} | {} | {:.0} | {:.0} | {} |",
            args.segments, t.segments_per_s, t.mb_per_s, t.sender
        );
    }
    let _ = writeln!(
        s,
        "| iceoryx2 | replay service (ingest thread; until `Stats` counts all) | {} | {:.0} | {:.0} | {} |",
        args.grpc_segments,
        r.service_shm.segments_per_s,
        r.service_shm.mb_per_s,
        r.service_shm.sender
    );
    for (name, t) in &r.grpc {
        let n = if name.starts_with("1 segment") {
            (args.grpc_segments / 5).max(1)
        } else {
            args.grpc_segments
        };
        let _ = writeln!(
            s,
            "| gRPC `Insert` | replay service, {name} | {n} | {:.0} | {:.0} | {} |",
            t.segments_per_s, t.mb_per_s, t.sender
        );
    }
    let _ = writeln!(
        s,
        "\n### Latency ({} segments paced at {} Hz)\n\n\
         | transport | receiver | what is timed | p50 (us) | p99 (us) | max (us) | sender |\n\
         |---|---|---|---:|---:|---:|---|",
        args.latency_segments, args.rate
    );
    for (name, l) in &r.shm_latency {
        let _ = writeln!(
            s,
            "| iceoryx2 | {name} | before `send` to the decoded `Segment` | {:.1} | {:.1} | {:.1} | {} |",
            l.p50_us, l.p99_us, l.max_us, l.sender
        );
    }
    let l = &r.grpc_latency;
    let _ = writeln!(
        s,
        "| gRPC `Insert` | replay service | one-segment call, round trip | {:.1} | {:.1} | {:.1} | {} |",
        l.p50_us, l.p99_us, l.max_us, l.sender
    );
    if let Some((plain, _)) = r.compression.first() {
        let _ = writeln!(
            s,
            "\n### Compression of `Insert` (real Hopper segments)\n\n\
             {} segments per row in calls of {}, Hopper stepped by a Gaussian policy. Bytes and \
             CPU times are per segment's protobuf message at tonic's levels (gzip 6, zstd 3), \
             measured in this process; segments/s is `Insert` into the replay service on \
             loopback with the actor's `insert_compression`. Break-even link: below this \
             speed, the transmission time a segment saves exceeds what compressing and \
             decompressing it costs, so a sender held back by the link gains from it.\n\n\
             | compression | bytes per segment | of plain | compress (us) | decompress (us) | \
             segments/s into the service | break-even link (Mbit/s) |\n\
             |---|---:|---:|---:|---:|---:|---:|",
            args.compression_segments, args.insert_batch
        );
        for (c, t) in &r.compression {
            let saved_bits = (plain.bytes - c.bytes) * 8.0;
            let cost_s = (c.compress_us + c.decompress_us) / 1e6;
            let even = if c.name == Compression::None || cost_s <= 0.0 {
                "-".to_string()
            } else {
                format!("{:.0}", saved_bits / cost_s / 1e6)
            };
            let _ = writeln!(
                s,
                "| {} | {:.0} | {:.1} % | {:.1} | {:.1} | {:.0} | {even} |",
                c.name,
                c.bytes,
                100.0 * c.bytes / plain.bytes,
                c.compress_us,
                c.decompress_us,
                t.segments_per_s
            );
        }
    }
    let _ = write!(s, "{END}");
    s
}

const TEMPLATE: &str = "# Segment transport benchmark\n\n\
How fast trajectory segments move from an actor to replay. Sizes are Hopper's: 1000-step \
segments, obs 11, act 3.\n\n\
<!-- transport-bench:begin -->\n<!-- transport-bench:end -->\n";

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
    mscv_metrics::replace_marked_block(
        std::path::Path::new(&args.out),
        BEGIN,
        END,
        &report(&args, &machine, &cpu, &results),
        TEMPLATE,
    )?;
    let out =
        std::fs::canonicalize(&args.out).map_or(args.out.clone(), |p| p.display().to_string());
    println!("wrote {out}");
    Ok(())
}
