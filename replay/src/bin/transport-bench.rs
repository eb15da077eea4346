//! Segment throughput and latency over the shared-memory channel, between two processes: this
//! process subscribes (the replay side) and starts itself again as the publisher (the actor
//! side). Writes its results into `docs/bench-transport.md`, between markers, leaving the rest of
//! the file alone.
//!
//! ```text
//! cargo run --release -p mscv-replay --bin transport-bench -- [--segments N]
//!     [--latency-segments N] [--rate HZ] [--subscriber-buffer N] [--out PATH]
//! ```

use std::fmt::Write as _;
use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use iceoryx2::prelude::{LogLevel, set_log_level};
use mscv_replay::shm::{ChannelConfig, SegmentPublisher, SegmentSubscriber};
use mscv_replay::{Replay, ReplayConfig};
use mscv_types::{Segment, SegmentHeader, flags};

/// Hopper-shaped segments: 1000 steps, obs 11, act 3.
const STEPS: usize = 1000;
const OBS: usize = 11;
const ACT: usize = 3;

const BEGIN: &str = "<!-- transport-bench:begin -->";
const END: &str = "<!-- transport-bench:end -->";

type Error = Box<dyn std::error::Error>;

struct Args {
    role: String,
    run: String,
    prefix: String,
    phase: String,
    segments: usize,
    latency_segments: usize,
    rate: f64,
    buffer: usize,
    out: String,
}

fn parse_args() -> Result<Args, Error> {
    let mut args = Args {
        role: "subscriber".into(),
        run: format!("bench-{}", std::process::id()),
        prefix: format!("iox2_bench{}_", std::process::id()),
        phase: String::new(),
        segments: 20_000,
        latency_segments: 2_000,
        rate: 500.0,
        buffer: ChannelConfig::new("x").subscriber_buffer,
        out: concat!(env!("CARGO_MANIFEST_DIR"), "/../docs/bench-transport.md").into(),
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut value = || it.next().ok_or(format!("{flag} needs a value"));
        match flag.as_str() {
            "--role" => args.role = value()?,
            "--run" => args.run = value()?,
            "--prefix" => args.prefix = value()?,
            "--phase" => args.phase = value()?,
            "--segments" => args.segments = value()?.parse()?,
            "--latency-segments" => args.latency_segments = value()?.parse()?,
            "--rate" => args.rate = value()?.parse()?,
            "--subscriber-buffer" => args.buffer = value()?.parse()?,
            "--out" => args.out = value()?,
            "--help" | "-h" => {
                println!(
                    "transport-bench [--segments N] [--latency-segments N] [--rate HZ] \
                     [--subscriber-buffer N] [--out PATH]"
                );
                std::process::exit(0);
            }
            other => return Err(format!("unknown flag {other}").into()),
        }
    }
    Ok(args)
}

fn channel(args: &Args) -> ChannelConfig {
    let mut config = ChannelConfig::new(args.run.clone());
    // a prefix of its own: the benchmark neither sees nor cleans anybody else's nodes
    config.resource_prefix = Some(args.prefix.clone());
    config.subscriber_buffer = args.buffer;
    config
}

fn unix_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

fn hopper_segment() -> Segment {
    // values of the right magnitude; the content does not matter to the transport
    let wave = |k: usize, scale: f32| -> Vec<f32> {
        (0..k).map(|i| (i as f32 * 0.37).sin() * scale).collect()
    };
    Segment {
        header: SegmentHeader {
            actor_id: 1,
            env_index: 0,
            episode: 0,
            seq: 0,
            policy_version: 0,
            start_step: 0,
            len: STEPS as u32,
            obs_dim: OBS as u32,
            act_dim: ACT as u32,
            flags: flags::EPISODE_START,
            episode_len: 0,
            episode_return: 0.0,
        },
        obs: wave(STEPS * OBS, 3.0),
        noise: wave(STEPS * ACT, 1.0),
        actions: wave(STEPS * ACT, 1.0),
        logp: wave(STEPS, 2.0),
        rewards: wave(STEPS, 1.0),
        next_obs: wave(OBS, 3.0),
    }
}

fn segment_bytes() -> usize {
    std::mem::size_of::<mscv_replay::shm::WireHeader>()
        + Segment::payload_len_for(STEPS, OBS, ACT) * std::mem::size_of::<f32>()
}

/// The actor side: sends `segments` segments, back to back or paced at `rate`; in the latency
/// phase each carries its send time (ns since the epoch) in `header.episode`.
fn publisher_main(args: &Args) -> Result<(), Error> {
    let publisher = SegmentPublisher::new(&channel(args))?;
    publisher.wait_for_subscriber(Duration::from_secs(10))?;
    let mut segment = hopper_segment();
    let paced = args.phase != "throughput";
    let period = Duration::from_secs_f64(1.0 / args.rate);
    let mut send_ns = Vec::with_capacity(args.segments);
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
    let (p50, p99) = (
        percentile(&mut send_ns, 0.50),
        percentile(&mut send_ns, 0.99),
    );
    println!(
        "sent {} in {:.2} s; `send` p50 {:.1} us, p99 {:.1} us",
        args.segments,
        start.elapsed().as_secs_f64(),
        p50 as f64 / 1e3,
        p99 as f64 / 1e3
    );
    Ok(())
}

fn percentile(v: &mut [u64], q: f64) -> u64 {
    if v.is_empty() {
        return 0;
    }
    v.sort_unstable();
    v[((v.len() - 1) as f64 * q).round() as usize]
}

/// Starts the publisher process for `phase` and returns it with its stdout.
fn spawn_publisher(
    args: &Args,
    phase: &str,
    segments: usize,
) -> Result<std::process::Child, Error> {
    Ok(Command::new(std::env::current_exe()?)
        .args([
            "--role",
            "publisher",
            "--run",
            &args.run,
            "--prefix",
            &args.prefix,
            "--phase",
            phase,
            "--segments",
            &segments.to_string(),
            "--rate",
            &args.rate.to_string(),
            "--subscriber-buffer",
            &args.buffer.to_string(),
        ])
        .stdout(Stdio::piped())
        .spawn()?)
}

fn finish_publisher(mut child: std::process::Child) -> Result<String, Error> {
    let stdout = child.stdout.take().ok_or("no publisher stdout")?;
    let line = BufReader::new(stdout)
        .lines()
        .map_while(Result::ok)
        .find(|l| l.starts_with("sent "))
        .unwrap_or_default();
    let status = child.wait()?;
    if !status.success() {
        return Err(format!("publisher failed: {status}").into());
    }
    Ok(line)
}

struct Throughput {
    segments_per_s: f64,
    mb_per_s: f64,
    publisher: String,
}

/// What the receiver does with each segment.
#[derive(Clone, Copy, PartialEq)]
enum Sink {
    /// Reads every value in place (zero copy), decodes nothing.
    ReadInPlace,
    /// Decodes into an owned, validated `Segment`.
    Decode,
    /// Decodes and inserts into a `Replay` (capacity 1M steps, so it also evicts).
    Insert,
}

/// Receives `n` segments as fast as they come.
fn throughput(args: &Args, sink: Sink) -> Result<Throughput, Error> {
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
    let publisher = finish_publisher(child)?;
    // the first arrival starts the clock, so n - 1 intervals were timed
    let segments_per_s = (args.segments - 1) as f64 / elapsed;
    Ok(Throughput {
        segments_per_s,
        mb_per_s: segments_per_s * segment_bytes() as f64 / 1e6,
        publisher,
    })
}

struct Latency {
    p50_us: f64,
    p99_us: f64,
    max_us: f64,
    publisher: String,
}

/// Receives paced segments and measures send-to-decoded latency; `busy` polls without pause,
/// otherwise with `receive_timeout`'s spin-yield-sleep backoff (what the replay service uses).
fn latency(args: &Args, busy: bool) -> Result<Latency, Error> {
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
    let publisher = finish_publisher(child)?;
    let us = |ns: u64| ns as f64 / 1e3;
    Ok(Latency {
        p50_us: us(percentile(&mut lat, 0.50)),
        p99_us: us(percentile(&mut lat, 0.99)),
        max_us: us(percentile(&mut lat, 1.0)),
        publisher,
    })
}

fn read_first(path: &str, key: &str) -> Option<String> {
    let text = std::fs::read_to_string(path).ok()?;
    text.lines()
        .find(|l| l.starts_with(key))
        .and_then(|l| l.split_once(':'))
        .map(|(_, v)| v.trim().to_string())
}

/// (busy, steal, total) jiffies over all CPUs, from the first line of /proc/stat.
fn cpu_jiffies() -> Option<(u64, u64, u64)> {
    let stat = std::fs::read_to_string("/proc/stat").ok()?;
    let v: Vec<u64> = stat
        .lines()
        .next()?
        .split_whitespace()
        .skip(1)
        .filter_map(|x| x.parse().ok())
        .collect();
    // user nice system idle iowait irq softirq steal ...
    let total: u64 = v.iter().take(8).sum();
    let idle = v.get(3)? + v.get(4)?;
    let steal = *v.get(7)?;
    Some((total - idle - steal, steal, total))
}

/// How busy the machine was while the benchmark ran, all processes together.
fn cpu_during(before: Option<(u64, u64, u64)>) -> String {
    match (before, cpu_jiffies()) {
        (Some((b0, s0, t0)), Some((b1, s1, t1))) if t1 > t0 => {
            let total = (t1 - t0) as f64;
            format!(
                "CPU during the run (all processes): {:.0} % busy, {:.0} % stolen by the hypervisor",
                100.0 * (b1 - b0) as f64 / total,
                100.0 * (s1 - s0) as f64 / total
            )
        }
        _ => "CPU during the run: unknown".into(),
    }
}

fn machine() -> String {
    let cpu = read_first("/proc/cpuinfo", "model name").unwrap_or_else(|| "unknown cpu".into());
    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    let mem = read_first("/proc/meminfo", "MemTotal")
        .and_then(|v| v.split_whitespace().next()?.parse::<u64>().ok())
        .map_or("unknown".into(), |kb| {
            format!("{:.0} GiB", kb as f64 / 1024.0 / 1024.0)
        });
    let kernel = std::fs::read_to_string("/proc/sys/kernel/osrelease")
        .map(|s| s.trim().to_string())
        .unwrap_or_else(|_| "unknown".into());
    let load = std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_else(|_| "unknown".into());
    format!("{cpu}, {cores} cores, {mem} RAM, Linux {kernel}; load average before the run {load}")
}

fn report(
    args: &Args,
    machine: &str,
    cpu: &str,
    t: &[(&str, Throughput)],
    l: &[(&str, Latency)],
) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "{BEGIN}");
    let _ = writeln!(
        s,
        "## Shared memory (iceoryx2 0.10.0)\n\n\
         Written by the benchmark itself; edit outside the markers.\n\n\
         - command: `cargo run --release -p mscv-replay --bin transport-bench -- --segments {} --latency-segments {} --rate {} --subscriber-buffer {}`\n\
         - machine: {machine}\n\
         - {cpu}\n\
         - segment: {STEPS} steps, obs {OBS}, act {ACT}: {} bytes (72-byte header + {} `f32`)\n\
         - two processes: the publisher (actor side) is this binary started again and copies a \
         `Segment` into shared memory per `send`; the subscriber (replay side) reads each sample \
         in place, or decodes it into an owned `Segment` (`from_payload`, which validates it), \
         or also inserts it into a `Replay`\n\
         - the load average and CPU use show how busy the machine was: on a loaded machine the \
         tails measure the scheduler more than the transport\n",
        args.segments,
        args.latency_segments,
        args.rate,
        args.buffer,
        segment_bytes(),
        Segment::payload_len_for(STEPS, OBS, ACT),
    );
    let _ = writeln!(
        s,
        "### Throughput ({} segments, publisher sending back to back)\n\n\
         | receiver | segments/s | MB/s | publisher |\n|---|---:|---:|---|",
        args.segments
    );
    for (name, t) in t {
        let _ = writeln!(
            s,
            "| {name} | {:.0} | {:.0} | {} |",
            t.segments_per_s, t.mb_per_s, t.publisher
        );
    }
    let _ = writeln!(
        s,
        "\n### Latency ({} segments paced at {} Hz, from before `send` to the decoded `Segment`)\n\n\
         | receiver | p50 (us) | p99 (us) | max (us) | publisher |\n|---|---:|---:|---:|---|",
        args.latency_segments, args.rate
    );
    for (name, l) in l {
        let _ = writeln!(
            s,
            "| {name} | {:.1} | {:.1} | {:.1} | {} |",
            l.p50_us, l.p99_us, l.max_us, l.publisher
        );
    }
    let _ = write!(s, "{END}");
    s
}

const TEMPLATE: &str = "# Segment transport benchmark\n\n\
How fast trajectory segments move from an actor to replay. Sizes are Hopper's: 1000-step \
segments, obs 11, act 3.\n\n\
<!-- transport-bench:begin -->\n<!-- transport-bench:end -->\n\n\
## gRPC insert\n\n\
<!-- grpc-insert-bench: the gRPC insert benchmark goes here: same segment shape, same machine, \
and the same columns as the tables above, so that the two transports compare directly. -->\n\n\
_Not measured yet._\n";

/// Replaces the text between the markers (creating the file from the template if needed).
fn write_report(path: &str, block: &str) -> Result<(), Error> {
    let text = std::fs::read_to_string(path).unwrap_or_else(|_| TEMPLATE.to_string());
    let text = match (text.find(BEGIN), text.find(END)) {
        (Some(b), Some(e)) if b < e => {
            format!("{}{block}{}", &text[..b], &text[e + END.len()..])
        }
        _ => format!("{}\n{block}\n", text.trim_end()),
    };
    std::fs::write(path, text)?;
    Ok(())
}

/// Removes what the benchmark's own resource prefix left: iceoryx2 keeps one small node counter
/// per prefix on purpose.
fn remove_prefix_counter(prefix: &str) {
    if let Ok(entries) = std::fs::read_dir("/dev/shm") {
        for entry in entries.flatten() {
            let name = entry.file_name().to_string_lossy().to_string();
            if name.starts_with(prefix) && name.ends_with(".global_mgmt") {
                let _ = std::fs::remove_file(entry.path());
            }
        }
    }
}

fn main() -> Result<(), Error> {
    set_log_level(LogLevel::Error);
    let args = parse_args()?;
    if args.role == "publisher" {
        return publisher_main(&args);
    }
    let machine = machine();
    println!("machine: {machine}");
    let before = cpu_jiffies();
    let mut t = Vec::new();
    for (name, sink) in [
        ("read in place (`receive_with`)", Sink::ReadInPlace),
        ("decode (`receive`)", Sink::Decode),
        ("decode + `Replay::insert`", Sink::Insert),
    ] {
        let r = throughput(&args, sink)?;
        println!(
            "throughput, {name}: {:.0} segments/s, {:.0} MB/s ({})",
            r.segments_per_s, r.mb_per_s, r.publisher
        );
        t.push((name, r));
    }
    let mut l = Vec::new();
    for (name, busy) in [
        ("busy poll (`receive`)", true),
        ("backoff (`receive_timeout`)", false),
    ] {
        let r = latency(&args, busy)?;
        println!(
            "latency, {name}: p50 {:.1} us, p99 {:.1} us, max {:.1} us ({})",
            r.p50_us, r.p99_us, r.max_us, r.publisher
        );
        l.push((name, r));
    }
    remove_prefix_counter(&args.prefix);
    let cpu = cpu_during(before);
    println!("{cpu}");
    write_report(&args.out, &report(&args, &machine, &cpu, &t, &l))?;
    let out =
        std::fs::canonicalize(&args.out).map_or(args.out.clone(), |p| p.display().to_string());
    println!("wrote {out}");
    Ok(())
}
