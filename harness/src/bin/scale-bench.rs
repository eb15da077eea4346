//! How many actors one replay service takes in: N synthetic actors, each a stream of
//! Hopper-shaped segments at a set rate, against one real replay service in its own process,
//! over iceoryx2 shared memory, gRPC `Insert` and gRPC `Insert` with TLS; then real `actor`
//! processes over shared memory against the same number over gRPC with TLS. Writes its results
//! into `docs/bench-scale.md`, between markers, leaving the rest of the file alone.
//!
//! ```text
//! cargo run --release -p mscv-harness --bin scale-bench -- --help
//! ```

use std::fmt::Write as _;
use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::Arc;
use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::time::{Duration, Instant};

use clap::{Parser, ValueEnum};
use iceoryx2::prelude::{LogLevel, set_log_level};
use mscv_actor::ActorConfig;
use mscv_algo::{AlgoConfig, Learner};
use mscv_harness::segment_bench::{
    ACT, OBS, STEPS, cpu_during, cpu_jiffies, hopper_segment, machine, percentile,
    remove_prefix_counter, segment_bytes,
};
use mscv_learner::service::{self, PolicyState};
use mscv_proto::client::{self, BearerToken, ReplayClient};
use mscv_proto::v1;
use mscv_replay::shm::{ChannelConfig, SegmentPublisher};
use mscv_replay_service::ServiceConfig;
use mscv_types::Segment;
use serde_json::{Value, json};
use tokio::runtime::Runtime;

const ENV: &str = "Hopper-v5";

const BEGIN: &str = "<!-- scale-bench:begin -->";
const END: &str = "<!-- scale-bench:end -->";

/// A point saturates when replay accepts less than this share of the offered segments.
const SATURATED_SHARE: f64 = 0.95;
/// ... or when its latency p99 is this many times the p99 of the transport's smallest N.
const P99_JUMP: f64 = 10.0;

/// The TLS variables of `mscv_proto::tls`; every child gets exactly the ones it needs.
const TLS_VARS: [&str; 4] = [
    "MSCV_TLS_CERT",
    "MSCV_TLS_KEY",
    "MSCV_TLS_CA",
    "MSCV_TLS_DOMAIN",
];

type Error = Box<dyn std::error::Error + Send + Sync>;

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Transport {
    /// iceoryx2 shared memory (actors on replay's machine).
    Shm,
    /// gRPC `Insert` on plain HTTP/2 (remote actors on a trusted network).
    Grpc,
    /// gRPC `Insert` over TLS (remote actors across hosts).
    GrpcTls,
}

impl Transport {
    fn name(self) -> &'static str {
        match self {
            Transport::Shm => "shared memory",
            Transport::Grpc => "gRPC",
            Transport::GrpcTls => "gRPC + TLS",
        }
    }

    fn flag(self) -> &'static str {
        match self {
            Transport::Shm => "shm",
            Transport::Grpc => "grpc",
            Transport::GrpcTls => "grpc-tls",
        }
    }

    fn tls(self) -> bool {
        self == Transport::GrpcTls
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Role {
    /// Runs every point and writes the report.
    Main,
    /// The replay service (`mscv_replay_service::run`) on 127.0.0.1:0 until stdin closes.
    Replay,
    /// A `PolicyService` serving one initial Hopper policy (version 0) until stdin closes.
    Policy,
    /// Synthetic actors over gRPC.
    LoadGrpc,
    /// Synthetic actors over shared memory.
    LoadShm,
}

/// Scale benchmark: synthetic actors against one replay service, then real actors.
///
/// Phase 1, synthetic actors. For each transport (`--transports`) and each N (`--n`), a fresh
/// replay service runs in a process of its own (this binary in its `replay` role, which runs
/// `mscv_replay_service::run` on 127.0.0.1, no learner, so every segment is policy version 0)
/// and a load generator in another (this binary again) plays N actors: N streams of valid
/// 1000-step Hopper segments (obs 11, act 3, 76,116 bytes), each with its own actor id and
/// sequence numbers, each at `--rate` segments/s, spread evenly in time. The first `--warmup`
/// seconds are not measured; then `--seconds` are. Over gRPC each stream has its own
/// connection (as a remote actor has) and, like the actor's insert task, sends what is due in
/// one `Insert` call of at most `--insert-batch` segments, with at most one call in flight; a
/// stream that has more than `--insert-buffer` segments due stalls (the actor's bounded queue
/// blocking its stepping), and the stalled segments are never offered. TLS uses a throwaway CA
/// (`scripts/make-test-ca.sh`, or `--tls-dir`); Insert carries the bearer token (`--token`).
/// Over shared memory the load generator holds N iceoryx2 publishers (one per actor process in
/// reality) on `--load-threads` threads; it creates the channel with `max_publishers` raised to
/// N before replay opens it. A send more than one period late is skipped (an actor blocked on
/// its send does not step meanwhile). Points with N above `--shm-max` are skipped for shared
/// memory (a host has as many shared-memory actors as cores).
///
/// Per point: offered segments/s (N x rate), sent segments/s, accepted segments/s (replay's
/// Stats, so it counts what replay took), replay CPU from /proc/<pid>/stat (cores, and
/// microseconds per accepted segment), load-generator CPU, latency p50/p99/max (gRPC: per
/// call, round trip; shared memory: per send), and after draining that replay accepted exactly
/// what was sent, per stream, none rejected as duplicate and no sequence gap. Saturation: the
/// smallest N where accepted < 0.95 x offered or the p99 is 10x that of the smallest N.
///
/// Phase 2, real actors (`--actors K`, 0 skips it): K `actor` processes (`--actor-bin`,
/// default target/<profile>/actor beside this binary) act for `--actor-seconds` with an
/// initial policy (a minimal `PolicyService` in this binary's `policy` role: actors wait for
/// the learner's first policy, and replay without a learner knows only version 0) against a
/// fresh replay service, first over shared memory, then over gRPC with TLS and the token. Reports
/// segments/s and steps/s of each, their ratio, and each actor's counts in replay's Stats
/// against what the actor says it delivered.
///
/// Results go into the markers of `--out`. Run it on an otherwise idle machine: on a busy one
/// the load generator and replay compete for cores with other work, and the tails measure the
/// scheduler.
#[derive(Debug, Clone, Parser)]
#[command(name = "scale-bench", verbatim_doc_comment)]
struct Args {
    /// Synthetic actor counts N, one point each per transport.
    #[arg(long, value_delimiter = ',', default_values_t = [16usize, 64, 256, 1024])]
    n: Vec<usize>,
    /// Segments per second per synthetic actor (one actor core steps Hopper at ~10-18k
    /// steps/s, 10-18 segments of 1000 steps).
    #[arg(long, default_value_t = 10.0)]
    rate: f64,
    /// Seconds measured per point.
    #[arg(long, default_value_t = 10.0)]
    seconds: f64,
    /// Seconds of load before the measurement of each point starts.
    #[arg(long, default_value_t = 2.0)]
    warmup: f64,
    /// Transports of the synthetic phase, comma-separated.
    #[arg(long, value_delimiter = ',', value_enum, default_values_t = [Transport::Shm, Transport::Grpc, Transport::GrpcTls])]
    transports: Vec<Transport>,
    /// Largest N measured over shared memory.
    #[arg(long, default_value_t = 256)]
    shm_max: usize,
    /// Most segments per Insert call (the actor's `insert_batch`).
    #[arg(long, default_value_t = ActorConfig::default().insert_batch)]
    insert_batch: usize,
    /// Segments a gRPC stream may have due before it stalls (the actor's `insert_buffer`).
    #[arg(long, default_value_t = ActorConfig::default().insert_buffer)]
    insert_buffer: usize,
    /// Threads of the load generator (tokio workers for gRPC, sender threads for shared memory).
    #[arg(long, default_value_t = 2)]
    load_threads: usize,
    /// Bearer token replay requires on Insert in the gRPC phases; "" runs without one.
    #[arg(long, default_value = "scale-bench-token")]
    token: String,
    /// Directory with ca.pem, server.pem and server.key (as `scripts/make-test-ca.sh` writes);
    /// default: a throwaway CA made for the run and removed after it.
    #[arg(long)]
    tls_dir: Option<PathBuf>,
    /// Real actor processes per transport in phase 2; 0 skips phase 2.
    #[arg(long, default_value_t = 2)]
    actors: usize,
    /// Seconds measured in each real-actor run (after every actor delivered its first segment).
    #[arg(long, default_value_t = 20.0)]
    actor_seconds: f64,
    /// The actor binary (default: `actor` beside this binary).
    #[arg(long)]
    actor_bin: Option<PathBuf>,
    /// Stepping threads per real actor (`actor --threads`).
    #[arg(long, default_value_t = 1)]
    actor_threads: usize,
    /// Environments per real actor (`actor --num-envs`).
    #[arg(long, default_value_t = ActorConfig::default().num_envs)]
    actor_envs: usize,
    /// Longest segment of a real actor (`actor --segment-len`); Hopper's episodes under the
    /// initial policy end sooner, and every episode end closes a segment.
    #[arg(long, default_value_t = 1000)]
    actor_segment_len: usize,
    /// The report to update.
    #[arg(long, default_value = concat!(env!("CARGO_MANIFEST_DIR"), "/../docs/bench-scale.md"))]
    out: String,
    #[arg(long, value_enum, default_value_t = Role::Main, hide = true)]
    role: Role,
    #[arg(long, default_value = "", hide = true)]
    addr: String,
    #[arg(long, default_value = "", hide = true)]
    run: String,
    #[arg(long, default_value = "", hide = true)]
    prefix: String,
    #[arg(long, default_value_t = 0, hide = true)]
    streams: usize,
}

fn bearer(args: &Args) -> Result<BearerToken, Error> {
    Ok(BearerToken::new(
        (!args.token.is_empty()).then_some(args.token.as_str()),
    )?)
}

/// Lets a process hold one socket per stream.
fn raise_open_files() {
    let mut lim = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: getrlimit and setrlimit read and write the local struct only
    unsafe {
        if libc::getrlimit(libc::RLIMIT_NOFILE, &mut lim) == 0 && lim.rlim_cur < lim.rlim_max {
            lim.rlim_cur = lim.rlim_max;
            libc::setrlimit(libc::RLIMIT_NOFILE, &lim);
        }
    }
}

/// Resolves when stdin closes: how the parent stops a role, also when the parent dies.
fn stdin_closed() -> impl std::future::Future<Output = ()> {
    let closed = tokio::task::spawn_blocking(|| {
        let mut sink = Vec::new();
        let _ = std::io::stdin().read_to_end(&mut sink);
    });
    async move {
        let _ = closed.await;
    }
}

// ---------------------------------------------------------------------------------------------
// Roles started by `main`
// ---------------------------------------------------------------------------------------------

/// The real replay service, no learner: only policy version 0 exists, which every segment
/// here carries. TLS from `MSCV_TLS_CERT`/`MSCV_TLS_KEY` when the parent sets them.
fn replay_main(args: &Args) -> Result<(), Error> {
    raise_open_files();
    // the replay process's own runtime: tokio's default, one worker per core
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    rt.block_on(async {
        let config = ServiceConfig {
            run: args.run.clone(),
            shm_prefix: Some(args.prefix.clone()),
            learner_addr: String::new(),
            stats_interval_secs: 3600,
            token: (!args.token.is_empty()).then(|| args.token.clone()),
            ..Default::default()
        };
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
        println!("addr {}", listener.local_addr()?);
        mscv_replay_service::run(config, listener, stdin_closed()).await?;
        Ok(())
    })
}

/// A `PolicyService` with one freshly initialised Hopper policy (version 0), for real actors to
/// act with; TLS from the environment as every server of the project.
fn policy_main() -> Result<(), Error> {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()?;
    rt.block_on(async {
        let learner = Learner::new(AlgoConfig::default(), OBS, ACT, 1)?;
        let state = PolicyState::new(ENV, "trpo", &learner.snapshot()?, 4)?;
        let listener = mscv_proto::bind(None, 0).await?;
        println!("addr {}", listener.local_addr()?);
        service::serve(
            state,
            mscv_proto::Auth::new(None)?,
            listener,
            stdin_closed(),
        )
        .await?;
        Ok(())
    })
}

/// The load generator's clock: stream `i` of `n` has segment slot `k` due at
/// `t0 + (k + i / n) / rate`; slots due from `warm_end` to `end` are measured.
#[derive(Debug, Clone, Copy)]
struct Schedule {
    t0: Instant,
    warm_end: Instant,
    end: Instant,
    period: f64,
}

impl Schedule {
    fn new(args: &Args) -> Schedule {
        let t0 = Instant::now();
        let warm_end = t0 + Duration::from_secs_f64(args.warmup);
        Schedule {
            t0,
            warm_end,
            end: warm_end + Duration::from_secs_f64(args.seconds),
            period: 1.0 / args.rate,
        }
    }

    fn due(&self, k: u64, phase: f64) -> Instant {
        self.t0 + Duration::from_secs_f64(self.period * (k as f64 + phase))
    }

    /// Slots of a stream with `phase` due by `t` (and before the end).
    fn slots(&self, t: Instant, phase: f64) -> u64 {
        let t = t.min(self.end);
        let x = t.duration_since(self.t0).as_secs_f64() / self.period - phase;
        if x < 0.0 {
            0
        } else {
            let k = x.floor() as u64 + 1;
            // a slot exactly at the end is not due
            if t == self.end && (x - x.floor()) < 1e-12 {
                k - 1
            } else {
                k
            }
        }
    }

    fn measured(&self, t: Instant) -> bool {
        t >= self.warm_end && t < self.end
    }

    /// Prints `start` and `stop` at the window's edges (the parent samples CPU and Stats then).
    fn announce(self) -> std::thread::JoinHandle<()> {
        std::thread::spawn(move || {
            for (at, word) in [(self.warm_end, "start"), (self.end, "stop")] {
                if let Some(wait) = at.checked_duration_since(Instant::now()) {
                    std::thread::sleep(wait);
                }
                println!("{word}");
            }
        })
    }
}

/// What one stream (or one sender thread) of the load generator did.
#[derive(Debug, Default)]
struct StreamOut {
    /// Segments sent per stream, in stream order.
    sent: Vec<(usize, u64)>,
    /// Slots not offered: a gRPC stream over its queue bound, a shared-memory send too late.
    stalled: u64,
    /// Segments sent in slots or calls that started in the measured window.
    window_sent: u64,
    /// Latencies (ns) of the calls or sends started in the measured window.
    latency_ns: Vec<u64>,
}

fn print_result(n: usize, outs: Vec<StreamOut>, error: Option<String>) {
    let mut sent = vec![0u64; n];
    let (mut stalled, mut window_sent) = (0u64, 0u64);
    let mut lat = Vec::new();
    for o in outs {
        for (i, s) in o.sent {
            sent[i] = s;
        }
        stalled += o.stalled;
        window_sent += o.window_sent;
        lat.extend(o.latency_ns);
    }
    let r = json!({
        "sent": sent,
        "stalled": stalled,
        "window_sent": window_sent,
        "ops": lat.len(),
        "p50_ns": percentile(&mut lat, 0.50),
        "p99_ns": percentile(&mut lat, 0.99),
        "max_ns": percentile(&mut lat, 1.0),
        "error": error,
    });
    println!("result {r}");
}

/// Synthetic actors over gRPC: one connection each, calls of what is due.
fn load_grpc_main(args: &Args) -> Result<(), Error> {
    raise_open_files();
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(args.load_threads.max(1))
        .enable_all()
        .build()?;
    let n = args.streams;
    rt.block_on(async {
        let token = bearer(args)?;
        // connect every stream first (TLS handshakes included), at most 64 at once
        let limit = Arc::new(tokio::sync::Semaphore::new(64));
        let mut connecting = tokio::task::JoinSet::new();
        for i in 0..n {
            let (addr, token, limit) = (args.addr.clone(), token.clone(), limit.clone());
            connecting.spawn(async move {
                let _permit = limit.acquire().await;
                let channel = client::connect(&addr).await?;
                Ok::<_, Error>((i, client::replay_client(channel, token)))
            });
        }
        let mut clients: Vec<Option<ReplayClient>> = vec![None; n];
        while let Some(r) = connecting.join_next().await {
            let (i, c) = r??;
            clients[i] = Some(c);
        }
        println!("ready");
        let schedule = Schedule::new(args);
        let announcer = schedule.announce();
        let mut streams = tokio::task::JoinSet::new();
        for (i, c) in clients.into_iter().enumerate() {
            let c = c.ok_or("a stream did not connect")?;
            let (batch, buffer) = (args.insert_batch.max(1) as u64, args.insert_buffer as u64);
            streams.spawn(grpc_stream(i, n, c, schedule, batch, buffer));
        }
        let mut outs = Vec::with_capacity(n);
        let mut error = None;
        while let Some(r) = streams.join_next().await {
            match r? {
                Ok(o) => outs.push(o),
                Err(e) => {
                    error.get_or_insert(e.0);
                    outs.push(e.1);
                }
            }
        }
        let _ = announcer.join();
        print_result(n, outs, error);
        Ok(())
    })
}

/// One synthetic remote actor: at each slot, one `Insert` call of what is due (up to `batch`);
/// at most one call in flight; more than `buffer` due stalls the rest. On error, the message
/// and what was sent before it.
async fn grpc_stream(
    i: usize,
    n: usize,
    mut client: ReplayClient,
    s: Schedule,
    batch: u64,
    buffer: u64,
) -> Result<StreamOut, (String, StreamOut)> {
    let template = Arc::new(hopper_segment(i as u32 + 1));
    let phase = i as f64 / n as f64;
    let mut out = StreamOut::default();
    let (mut sent, mut stalled) = (0u64, 0u64);
    loop {
        let now = Instant::now();
        if now >= s.end {
            break;
        }
        let mut due = s.slots(now, phase) - stalled;
        if due > sent + buffer {
            stalled += due - sent - buffer;
            due = sent + buffer;
        }
        if due == sent {
            let next = s.due(sent + stalled, phase);
            if next >= s.end {
                break;
            }
            tokio::time::sleep_until(next.into()).await;
            continue;
        }
        let take = (due - sent).min(batch);
        let tpl = template.clone();
        // made when the stream asks for each: the actor builds its call's messages first, which
        // costs the same CPU and more memory
        let messages = (sent..sent + take).map(move |seq| {
            let mut m = v1::Segment::from(&*tpl);
            if let Some(h) = m.header.as_mut() {
                h.seq = seq;
            }
            m
        });
        let started = Instant::now();
        let r = client.insert(tokio_stream::iter(messages)).await;
        let took = started.elapsed().as_nanos() as u64;
        let r = match r {
            Ok(r) => r.into_inner(),
            Err(e) => {
                out.sent.push((i, sent));
                out.stalled = stalled;
                return Err((format!("stream {i}: Insert failed: {e}"), out));
            }
        };
        if u64::from(r.accepted) != take {
            out.sent.push((i, sent + u64::from(r.accepted)));
            out.stalled = stalled;
            return Err((
                format!(
                    "stream {i}: replay accepted {} of {take}: {:?}",
                    r.accepted,
                    r.rejections.first().map(|j| &j.reason)
                ),
                out,
            ));
        }
        if s.measured(started) {
            out.latency_ns.push(took);
            out.window_sent += take;
        }
        sent += take;
    }
    out.sent.push((i, sent));
    out.stalled = stalled;
    Ok(out)
}

/// Synthetic co-located actors: N publishers on `--load-threads` threads.
fn load_shm_main(args: &Args) -> Result<(), Error> {
    let n = args.streams;
    let mut config = ChannelConfig::with_prefix(args.run.clone(), Some(args.prefix.clone()));
    // this process creates the channel, so its limit holds; replay's default is 64
    config.max_publishers = config.max_publishers.max(n);
    let publishers = (0..n)
        .map(|_| SegmentPublisher::new(&config))
        .collect::<Result<Vec<_>, _>>()?;
    println!("ready");
    for p in &publishers {
        p.wait_for_subscriber(Duration::from_secs(60))?;
    }
    let schedule = Schedule::new(args);
    let announcer = schedule.announce();
    let threads = args.load_threads.clamp(1, n.max(1));
    let results: Vec<Result<StreamOut, (String, StreamOut)>> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..threads)
            .map(|j| {
                let mine: Vec<(usize, &SegmentPublisher)> = publishers
                    .iter()
                    .enumerate()
                    .filter(|(i, _)| i % threads == j)
                    .collect();
                scope.spawn(move || shm_sender(mine, n, schedule))
            })
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|_| Err(("sender panicked".into(), StreamOut::default())))
            })
            .collect()
    });
    let _ = announcer.join();
    let mut outs = Vec::new();
    let mut error = None;
    for r in results {
        match r {
            Ok(o) => outs.push(o),
            Err((e, o)) => {
                error.get_or_insert(e);
                outs.push(o);
            }
        }
    }
    print_result(n, outs, error);
    // the publishers stay until the parent has seen replay take every segment
    let mut sink = Vec::new();
    let _ = std::io::stdin().read_to_end(&mut sink);
    drop(publishers);
    Ok(())
}

/// One sender thread: its streams' slots in time order, one `send` each.
fn shm_sender(
    mine: Vec<(usize, &SegmentPublisher)>,
    n: usize,
    s: Schedule,
) -> Result<StreamOut, (String, StreamOut)> {
    let mut segments: Vec<Segment> = mine
        .iter()
        .map(|(i, _)| hopper_segment(*i as u32 + 1))
        .collect();
    let mut seqs = vec![0u64; mine.len()];
    let mut out = StreamOut::default();
    let late = Duration::from_secs_f64(s.period);
    'slots: for k in 0u64.. {
        for (j, (i, publisher)) in mine.iter().enumerate() {
            let due = s.due(k, *i as f64 / n as f64);
            if due >= s.end {
                break 'slots;
            }
            let now = Instant::now();
            if let Some(wait) = due.checked_duration_since(now) {
                std::thread::sleep(wait);
            } else if now - due > late {
                // an actor whose send blocked this long did not step meanwhile
                out.stalled += 1;
                continue;
            }
            segments[j].header.seq = seqs[j];
            let started = Instant::now();
            if let Err(e) = publisher.send(&segments[j]) {
                out.sent = mine.iter().map(|(i, _)| *i).zip(seqs).collect();
                return Err((format!("stream {i}: send failed: {e}"), out));
            }
            if s.measured(started) {
                out.latency_ns.push(started.elapsed().as_nanos() as u64);
                out.window_sent += 1;
            }
            seqs[j] += 1;
        }
    }
    out.sent = mine.iter().map(|(i, _)| *i).zip(seqs).collect();
    Ok(out)
}

// ---------------------------------------------------------------------------------------------
// The parent's side
// ---------------------------------------------------------------------------------------------

/// A child process whose stdout lines arrive on a channel and whose stdin, when closed, stops it.
struct Proc {
    name: String,
    child: Child,
    stdin: Option<ChildStdin>,
    lines: Receiver<String>,
}

impl Proc {
    fn spawn(name: &str, mut cmd: Command) -> Result<Proc, Error> {
        let mut child = cmd
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .spawn()
            .map_err(|e| format!("cannot start {name}: {e}"))?;
        let stdout = child.stdout.take().ok_or("no child stdout")?;
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        Ok(Proc {
            name: name.to_string(),
            stdin: child.stdin.take(),
            child,
            lines: rx,
        })
    }

    /// The rest of the first line that starts with `prefix`.
    fn expect(&mut self, prefix: &str, timeout: Duration) -> Result<String, Error> {
        let deadline = Instant::now() + timeout;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match self.lines.recv_timeout(left) {
                Ok(l) if l.starts_with(prefix) => return Ok(l[prefix.len()..].trim().to_string()),
                Ok(_) => {}
                Err(RecvTimeoutError::Timeout) => {
                    return Err(format!("{}: no {prefix:?} within {timeout:?}", self.name).into());
                }
                Err(RecvTimeoutError::Disconnected) => {
                    let status = self.child.wait()?;
                    return Err(format!("{} ended ({status}) before {prefix:?}", self.name).into());
                }
            }
        }
    }

    fn pid(&self) -> u32 {
        self.child.id()
    }

    /// Closes stdin and waits; kills it after `timeout`.
    fn stop(mut self, timeout: Duration) -> Result<(), Error> {
        drop(self.stdin.take());
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(status) = self.child.try_wait()? {
                return if status.success() {
                    Ok(())
                } else {
                    Err(format!("{} exited with {status}", self.name).into())
                };
            }
            if Instant::now() > deadline {
                let _ = self.child.kill();
                let _ = self.child.wait();
                return Err(format!("{} did not stop; killed", self.name).into());
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

/// The certificates of the TLS phases.
#[derive(Debug, Clone)]
struct TlsFiles {
    dir: PathBuf,
    /// Made for this run (and removed after it).
    made: bool,
}

impl TlsFiles {
    fn get(args: &Args) -> Result<TlsFiles, Error> {
        if let Some(dir) = &args.tls_dir {
            return Ok(TlsFiles {
                dir: dir.clone(),
                made: false,
            });
        }
        let dir = std::env::temp_dir().join(format!("scale-bench-tls-{}", std::process::id()));
        let script = concat!(env!("CARGO_MANIFEST_DIR"), "/../scripts/make-test-ca.sh");
        let status = Command::new("bash")
            .arg(script)
            .arg(&dir)
            .stdout(Stdio::null())
            .status()?;
        if !status.success() {
            return Err(format!("{script} failed: {status}").into());
        }
        Ok(TlsFiles { dir, made: true })
    }

    fn file(&self, name: &str) -> PathBuf {
        self.dir.join(name)
    }
}

/// What the parent knows for every child it starts.
struct Ctx {
    args: Args,
    pid: u32,
    exe: PathBuf,
    rt: Runtime,
    tls: Option<TlsFiles>,
}

#[derive(Clone, Copy, PartialEq)]
enum TlsSide {
    Off,
    Server,
    Client,
}

impl Ctx {
    fn prefix(&self) -> String {
        format!("iox2_sc{}_", self.pid)
    }

    /// `cmd` with the TLS variables of `side` only.
    fn tls_env(&self, cmd: &mut Command, side: TlsSide) -> Result<(), Error> {
        for v in TLS_VARS {
            cmd.env_remove(v);
        }
        if side == TlsSide::Off {
            return Ok(());
        }
        let tls = self.tls.as_ref().ok_or("TLS files missing")?;
        match side {
            TlsSide::Server => {
                cmd.env("MSCV_TLS_CERT", tls.file("server.pem"));
                cmd.env("MSCV_TLS_KEY", tls.file("server.key"));
            }
            TlsSide::Client => {
                cmd.env("MSCV_TLS_CA", tls.file("ca.pem"));
            }
            TlsSide::Off => {}
        }
        Ok(())
    }

    fn role(&self, role: &str, extra: &[String], side: TlsSide) -> Result<Command, Error> {
        let mut cmd = Command::new(&self.exe);
        cmd.args(["--role", role]).args(extra);
        self.tls_env(&mut cmd, side)?;
        Ok(cmd)
    }

    fn common(&self, run: &str) -> Vec<String> {
        let a = &self.args;
        [
            ("--run", run.to_string()),
            ("--prefix", self.prefix()),
            ("--rate", a.rate.to_string()),
            ("--seconds", a.seconds.to_string()),
            ("--warmup", a.warmup.to_string()),
            ("--insert-batch", a.insert_batch.to_string()),
            ("--insert-buffer", a.insert_buffer.to_string()),
            ("--load-threads", a.load_threads.to_string()),
        ]
        .into_iter()
        .flat_map(|(k, v)| [k.to_string(), v])
        .collect()
    }
}

/// A replay service in its own process, and the parent's Stats connection to it.
struct ReplayProc {
    proc: Proc,
    addr: String,
    client: ReplayClient,
}

impl ReplayProc {
    fn start(ctx: &Ctx, run: &str, tls: bool, token: &str) -> Result<ReplayProc, Error> {
        let side = if tls { TlsSide::Server } else { TlsSide::Off };
        let mut extra = ctx.common(run);
        extra.extend(["--token".into(), token.into()]);
        let mut proc = Proc::spawn("replay", ctx.role("replay", &extra, side)?)?;
        let addr = proc.expect("addr ", Duration::from_secs(60))?;
        // this process has MSCV_TLS_CA when any phase uses TLS; the scheme picks the dial
        let url = format!("{}://{addr}", if tls { "https" } else { "http" });
        let client = ctx.rt.block_on(async {
            let deadline = Instant::now() + Duration::from_secs(30);
            loop {
                let tried = async {
                    let channel = client::connect(&url).await?;
                    let mut c = client::replay_client(channel, BearerToken::default());
                    c.stats(v1::ReplayStatsRequest {}).await?;
                    Ok::<_, Error>(c)
                };
                match tried.await {
                    Ok(c) => return Ok(c),
                    Err(e) if Instant::now() > deadline => {
                        return Err(format!("replay at {url} does not answer: {e}"));
                    }
                    Err(_) => tokio::time::sleep(Duration::from_millis(25)).await,
                }
            }
        })?;
        Ok(ReplayProc { proc, addr, client })
    }

    fn stats(&self, rt: &Runtime) -> Result<v1::ReplayStats, Error> {
        let mut c = self.client.clone();
        Ok(rt
            .block_on(c.stats(v1::ReplayStatsRequest {}))?
            .into_inner())
    }

    /// Stops the service. The Stats connection goes first: the server lets open connections
    /// finish for its grace period (5 s) before it returns.
    fn stop(self) -> Result<(), Error> {
        drop(self.client);
        self.proc.stop(Duration::from_secs(30))
    }

    /// Polls Stats until `done` holds for it or `timeout` passes; the last answer.
    fn wait_for(
        &self,
        rt: &Runtime,
        timeout: Duration,
        done: impl Fn(&v1::ReplayStats) -> bool,
    ) -> Result<v1::ReplayStats, Error> {
        let deadline = Instant::now() + timeout;
        loop {
            let s = self.stats(rt)?;
            if done(&s) || Instant::now() > deadline {
                return Ok(s);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

fn clock_ticks() -> f64 {
    // SAFETY: sysconf reads a constant
    let t = unsafe { libc::sysconf(libc::_SC_CLK_TCK) };
    if t > 0 { t as f64 } else { 100.0 }
}

/// User plus system CPU seconds of process `pid` so far, from /proc/<pid>/stat.
fn proc_cpu_s(pid: u32) -> f64 {
    let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else {
        return 0.0;
    };
    // fields after the command name (which may hold spaces) start at field 3, the state
    let Some((_, rest)) = stat.rsplit_once(')') else {
        return 0.0;
    };
    let f: Vec<u64> = rest
        .split_whitespace()
        .skip(11)
        .take(2)
        .filter_map(|x| x.parse().ok())
        .collect();
    f.iter().sum::<u64>() as f64 / clock_ticks()
}

/// CPU and Stats at one edge of a measured window.
#[derive(Debug, Clone, Copy)]
struct Sample {
    at: Instant,
    accepted: u64,
    steps: u64,
    replay_cpu: f64,
    load_cpu: f64,
}

fn sample(ctx: &Ctx, replay: &ReplayProc, load: &[u32]) -> Result<Sample, Error> {
    let at = Instant::now();
    let (replay_cpu, load_cpu) = (
        proc_cpu_s(replay.proc.pid()),
        load.iter().map(|&p| proc_cpu_s(p)).sum(),
    );
    let s = replay.stats(&ctx.rt)?;
    Ok(Sample {
        at,
        accepted: s.accepted_segments,
        steps: s.actors.iter().map(|a| a.steps).sum(),
        replay_cpu,
        load_cpu,
    })
}

/// Replay's CPU with nothing to take in (its ingest thread polls the channel, sleeping 100 us
/// between polls once idle), in cores, over `seconds`.
fn idle_replay_cores(ctx: &Ctx, seconds: f64) -> Result<f64, Error> {
    let replay = ReplayProc::start(ctx, &format!("scale-{}-idle", ctx.pid), false, "")?;
    // past its start-up
    std::thread::sleep(Duration::from_millis(500));
    let s0 = sample(ctx, &replay, &[])?;
    std::thread::sleep(Duration::from_secs_f64(seconds));
    let s1 = sample(ctx, &replay, &[])?;
    replay.stop()?;
    Ok((s1.replay_cpu - s0.replay_cpu) / s1.at.duration_since(s0.at).as_secs_f64())
}

/// One measured point of the synthetic phase.
#[derive(Debug, Clone)]
struct Point {
    transport: Transport,
    n: usize,
    offered: f64,
    sent: f64,
    accepted: f64,
    replay_cores: f64,
    replay_us_per_segment: f64,
    load_cores: f64,
    p50_ms: f64,
    p99_ms: f64,
    max_ms: f64,
    stalled: u64,
    /// Accepted == sent per stream, nothing rejected, no sequence gap; or what was wrong.
    check: Result<u64, String>,
}

fn run_point(ctx: &Ctx, transport: Transport, n: usize, idx: usize) -> Result<Point, Error> {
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

/// One run of real actors.
#[derive(Debug, Clone)]
struct ActorRun {
    transport: Transport,
    segments_per_s: f64,
    steps_per_s: f64,
    replay_us_per_segment: f64,
    replay_cores: f64,
    actor_cores: f64,
    /// (actor id, segments replay accepted, segments it delivered, steps accepted, steps taken)
    actors: Vec<(u32, u64, u64, u64, u64)>,
    check: Result<u64, String>,
    warnings: u64,
}

/// What an actor's log says: its final counts and how many warnings and errors it logged.
#[derive(Debug, Default)]
struct ActorLog {
    stopped: Option<(u64, u64)>,
    warnings: u64,
    first_problem: Option<String>,
}

fn actor_bin(args: &Args, exe: &Path) -> PathBuf {
    args.actor_bin
        .clone()
        .unwrap_or_else(|| exe.with_file_name("actor"))
}

fn actor_run(ctx: &Ctx, transport: Transport, idx: usize) -> Result<ActorRun, Error> {
    let a = &ctx.args;
    let tls = transport.tls();
    let run = format!("scale-{}-actors{idx}", ctx.pid);
    let server_side = if tls { TlsSide::Server } else { TlsSide::Off };
    let client_side = if tls { TlsSide::Client } else { TlsSide::Off };
    let mut policy = Proc::spawn("policy server", ctx.role("policy", &[], server_side)?)?;
    let policy_addr = policy.expect("addr ", Duration::from_secs(60))?;
    let token = if transport == Transport::Shm {
        ""
    } else {
        &a.token
    };
    let replay = ReplayProc::start(ctx, &run, tls, token)?;
    let bin = actor_bin(a, &ctx.exe);
    let mut actors = Vec::new();
    let mut logs = Vec::new();
    for k in 0..a.actors {
        let mut cmd = Command::new(&bin);
        cmd.args([
            "--actor-id",
            &(k + 1).to_string(),
            "--env",
            ENV,
            "--num-envs",
            &a.actor_envs.to_string(),
            "--threads",
            &a.actor_threads.to_string(),
            "--seed",
            &k.to_string(),
            "--segment-len",
            &a.actor_segment_len.to_string(),
            "--learner-addr",
            &policy_addr,
            "--log-format",
            "json",
            "--log-interval-secs",
            "3600",
        ]);
        match transport {
            Transport::Shm => cmd.args([
                "--transport",
                "shm",
                "--run",
                &run,
                "--shm-prefix",
                &ctx.prefix(),
            ]),
            _ => cmd.args(["--transport", "grpc", "--replay-addr", &replay.addr]),
        };
        ctx.tls_env(&mut cmd, client_side)?;
        cmd.env_remove("MSCV_TOKEN");
        if !token.is_empty() {
            cmd.env("MSCV_TOKEN", token);
        }
        let mut child = cmd
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|e| {
                format!(
                    "cannot start {}: {e} (build it: cargo build --release -p mscv-actor)",
                    bin.display()
                )
            })?;
        let stderr = child.stderr.take().ok_or("no actor stderr")?;
        // the actor's log, read until the pipe closes (when it exits)
        let log = std::thread::spawn(move || {
            let mut l = ActorLog::default();
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                let Ok(v) = serde_json::from_str::<Value>(&line) else {
                    continue;
                };
                let level = v["level"].as_str().unwrap_or("");
                if level == "WARN" || level == "ERROR" {
                    l.warnings += 1;
                    l.first_problem.get_or_insert(line.clone());
                }
                let f = &v["fields"];
                if f["message"] == "actor stopped" {
                    l.stopped = Some((
                        f["segments"].as_u64().unwrap_or(0),
                        f["steps"].as_u64().unwrap_or(0),
                    ));
                }
            }
            l
        });
        actors.push(child);
        logs.push(log);
    }
    let k = a.actors;
    // acting begins once an actor has its policy and its environments: measure after every
    // actor delivered something
    let started = replay.wait_for(&ctx.rt, Duration::from_secs(120), |s| {
        s.actors.len() >= k && s.actors.iter().all(|c| c.segments > 0)
    })?;
    let pids: Vec<u32> = actors.iter().map(|c| c.id()).collect();
    let outcome = (|| -> Result<(Sample, Sample), Error> {
        if started.actors.len() < k {
            return Err(format!(
                "only {} of {k} actors delivered within 120 s",
                started.actors.len()
            )
            .into());
        }
        let s0 = sample(ctx, &replay, &pids)?;
        std::thread::sleep(Duration::from_secs_f64(a.actor_seconds));
        let s1 = sample(ctx, &replay, &pids)?;
        Ok((s0, s1))
    })();
    for c in &actors {
        // SAFETY: kill(2) on our own child's pid; SIGTERM lets it flush and deliver
        unsafe {
            libc::kill(c.id() as libc::pid_t, libc::SIGTERM);
        }
    }
    for c in &mut actors {
        let deadline = Instant::now() + Duration::from_secs(30);
        while c.try_wait()?.is_none() {
            if Instant::now() > deadline {
                let _ = c.kill();
                break;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let _ = c.wait();
    }
    let reports: Vec<ActorLog> = logs
        .into_iter()
        .map(|l| l.join().unwrap_or_default())
        .collect();
    let (s0, s1) = outcome?;
    let delivered: u64 = reports
        .iter()
        .filter_map(|r| r.stopped)
        .map(|(s, _)| s)
        .sum();
    let stats = replay.wait_for(&ctx.rt, Duration::from_secs(30), |s| {
        s.accepted_segments + s.rejected_segments >= delivered
    })?;
    replay.stop()?;
    policy.stop(Duration::from_secs(30))?;
    let mut per_actor = Vec::new();
    let mut wrong = Vec::new();
    for (k, r) in reports.iter().enumerate() {
        let id = k as u32 + 1;
        let c = stats.actors.iter().find(|c| c.actor_id == id);
        let (seg, steps) = c.map_or((0, 0), |c| (c.segments, c.steps));
        match r.stopped {
            Some((ds, dt)) => {
                if (ds, dt) != (seg, steps) {
                    wrong.push(format!(
                        "actor {id}: delivered {ds} segments ({dt} steps), replay accepted {seg} ({steps})"
                    ));
                }
                per_actor.push((id, seg, ds, steps, dt));
            }
            None => wrong.push(format!("actor {id} did not report its counts")),
        }
    }
    if stats.rejected_segments > 0 {
        wrong.push(format!(
            "{} rejected ({:?})",
            stats.rejected_segments, stats.rejected_by_reason
        ));
    }
    if stats.lost_segments > 0 {
        wrong.push(format!("{} lost (sequence gaps)", stats.lost_segments));
    }
    let warnings: u64 = reports.iter().map(|r| r.warnings).sum();
    if let Some(p) = reports.iter().find_map(|r| r.first_problem.clone()) {
        eprintln!("actor warning: {p}");
    }
    let secs = s1.at.duration_since(s0.at).as_secs_f64().max(1e-9);
    let accepted = (s1.accepted - s0.accepted) as f64;
    Ok(ActorRun {
        transport,
        segments_per_s: accepted / secs,
        steps_per_s: (s1.steps - s0.steps) as f64 / secs,
        replay_us_per_segment: if accepted > 0.0 {
            (s1.replay_cpu - s0.replay_cpu) * 1e6 / accepted
        } else {
            0.0
        },
        replay_cores: (s1.replay_cpu - s0.replay_cpu) / secs,
        actor_cores: (s1.load_cpu - s0.load_cpu) / secs,
        actors: per_actor,
        check: if wrong.is_empty() {
            Ok(stats.accepted_segments)
        } else {
            Err(wrong.join("; "))
        },
        warnings,
    })
}

// ---------------------------------------------------------------------------------------------
// Machine, report
// ---------------------------------------------------------------------------------------------

fn command(a: &Args) -> String {
    let list = |v: &[usize]| v.iter().map(usize::to_string).collect::<Vec<_>>().join(",");
    let transports = a
        .transports
        .iter()
        .map(|t| t.flag())
        .collect::<Vec<_>>()
        .join(",");
    format!(
        "cargo run{} -p mscv-harness --bin scale-bench -- --n {} --rate {} --seconds {} \
         --warmup {} --transports {transports} --shm-max {} --insert-batch {} --insert-buffer {} \
         --load-threads {} --actors {} --actor-seconds {} --actor-threads {} --actor-envs {} \
         --actor-segment-len {}",
        // the dev profile is optimized too, so the report must say which one ran
        if cfg!(debug_assertions) {
            ""
        } else {
            " --release"
        },
        list(&a.n),
        a.rate,
        a.seconds,
        a.warmup,
        a.shm_max,
        a.insert_batch,
        a.insert_buffer,
        a.load_threads,
        a.actors,
        a.actor_seconds,
        a.actor_threads,
        a.actor_envs,
        a.actor_segment_len,
    )
}

/// The smallest N of `transport` that bends: (N, why).
fn saturation(points: &[Point], transport: Transport) -> Option<(usize, String)> {
    let mine: Vec<&Point> = points.iter().filter(|p| p.transport == transport).collect();
    let base_p99 = mine.first()?.p99_ms;
    for p in &mine {
        if p.accepted < SATURATED_SHARE * p.offered {
            return Some((
                p.n,
                format!(
                    "accepted {:.0} of {:.0} offered segments/s ({:.0} %)",
                    p.accepted,
                    p.offered,
                    100.0 * p.accepted / p.offered
                ),
            ));
        }
        if base_p99 > 0.0 && p.p99_ms > P99_JUMP * base_p99 {
            return Some((
                p.n,
                format!(
                    "latency p99 {:.1} ms, {:.0}x the {:.2} ms at N = {}",
                    p.p99_ms,
                    p.p99_ms / base_p99,
                    base_p99,
                    mine[0].n
                ),
            ));
        }
    }
    None
}

fn report(
    a: &Args,
    machine: &str,
    cpu: &str,
    idle: f64,
    points: &[Point],
    skipped: &[String],
    actors: &[ActorRun],
) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "{BEGIN}");
    let _ = writeln!(
        s,
        "Written by the benchmark itself; edit outside the markers.\n\n\
         - command: `{}`\n\
         - machine: {machine}\n\
         - {cpu}\n\
         - load: N synthetic actors, each {} segments/s of {STEPS}-step Hopper segments (obs {OBS}, \
         act {ACT}: {} bytes, {:.0} KB/s per actor), distinct actor ids, consecutive sequence \
         numbers; {} s of load, then {} s measured per point\n\
         - each point: a fresh replay service in its own process (`mscv_replay_service::run` on \
         127.0.0.1, no learner) and the load generator in another; replay CPU from \
         /proc/<pid>/stat over the measured seconds\n\
         - gRPC: one connection per actor, `Insert` calls of what is due (at most {}, the \
         actor's `insert_batch`; queue bound {}), bearer token {}; TLS: a throwaway CA \
         (`scripts/make-test-ca.sh`), rustls on both ends\n\
         - shared memory: N iceoryx2 publishers in the load generator on {} threads, the \
         channel's `max_publishers` raised to N; N above {} not run\n\
         - latency: gRPC per call (round trip: sent, decoded, stored, answered); shared memory \
         per `send` (copy into shared memory, waiting for room when replay lags)\n\
         - replay with nothing to take in used {idle:.3} cores (its ingest thread polls the \
         channel); \"above idle\" subtracts that\n",
        command(a),
        a.rate,
        segment_bytes(),
        a.rate * segment_bytes() as f64 / 1e3,
        a.warmup,
        a.seconds,
        a.insert_batch,
        a.insert_buffer,
        if a.token.is_empty() { "off" } else { "on" },
        a.load_threads,
        a.shm_max,
    );
    let _ = writeln!(
        s,
        "### Synthetic actors into one replay service\n\n\
         | transport | N | offered seg/s | sent seg/s | accepted seg/s | accepted / offered | \
         replay CPU (cores) | replay CPU per segment (us) | the same above idle (us) | load \
         generator CPU (cores) | latency p50 / p99 / max (ms) | MB/s accepted | all sent \
         accepted once |\n\
         |---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|---:|---|"
    );
    for p in points {
        let check = match &p.check {
            Ok(n) => format!("yes ({n})"),
            Err(e) => format!("**no**: {e}"),
        };
        let stalled = if p.stalled > 0 {
            format!(" ({} slots stalled)", p.stalled)
        } else {
            String::new()
        };
        let _ = writeln!(
            s,
            "| {} | {} | {:.0} | {:.0}{stalled} | {:.0} | {:.2} | {:.2} | {:.0} | {:.0} | {:.2} | {:.2} / {:.2} / {:.1} | {:.0} | {check} |",
            p.transport.name(),
            p.n,
            p.offered,
            p.sent,
            p.accepted,
            p.accepted / p.offered,
            p.replay_cores,
            p.replay_us_per_segment,
            (p.replay_cores - idle).max(0.0) * 1e6 / p.accepted.max(1e-9),
            p.load_cores,
            p.p50_ms,
            p.p99_ms,
            p.max_ms,
            p.accepted * segment_bytes() as f64 / 1e6,
        );
    }
    for k in skipped {
        let _ = writeln!(s, "\n{k}");
    }
    let _ = writeln!(
        s,
        "\n### Saturation\n\nThe smallest N where replay accepted less than {:.0} % of the \
         offered segments/s or the latency p99 reached {P99_JUMP:.0}x that of the smallest N:\n",
        100.0 * SATURATED_SHARE
    );
    for t in &a.transports {
        if !points.iter().any(|p| p.transport == *t) {
            continue;
        }
        let line = match saturation(points, *t) {
            Some((n, why)) => {
                let p = points.iter().find(|p| p.transport == *t && p.n == n);
                let cpu = p.map_or(0.0, |p| p.replay_cores + p.load_cores);
                format!(
                    "N = {n} ({n} x {} = {:.0} segments/s offered): {why}; replay and load \
                     generator used {cpu:.2} of the {} cores",
                    a.rate,
                    n as f64 * a.rate,
                    std::thread::available_parallelism().map_or(0, |c| c.get())
                )
            }
            None => {
                let top = points
                    .iter()
                    .filter(|p| p.transport == *t)
                    .map(|p| p.n)
                    .max()
                    .unwrap_or(0);
                format!("none up to N = {top}")
            }
        };
        let _ = writeln!(s, "- {}: {line}", t.name());
    }
    if !actors.is_empty() {
        let _ = writeln!(
            s,
            "\n### Real actors, shared memory against gRPC with TLS\n\n\
             {} `actor` processes each ({} thread, {} environments, segments of at most {} steps; \
             Hopper's episodes under the initial policy are far shorter, and an episode end \
             closes a segment), acting with an initial policy from a minimal `PolicyService`, \
             into a fresh replay service; measured for {} s once every actor had delivered; \
             then SIGTERM, each actor delivers what it holds, and replay's per-actor counts \
             (Stats `actors`) are compared with what each actor says it delivered.\n\n\
             | transport | segments/s | steps/s | replay CPU (cores) | replay CPU per segment (us) | \
             actors' CPU (cores) | steps per actor CPU-second | per actor: accepted / delivered \
             segments, steps | none lost or duplicated |\n\
             |---|---:|---:|---:|---:|---:|---:|---|---|",
            a.actors, a.actor_threads, a.actor_envs, a.actor_segment_len, a.actor_seconds
        );
        for r in actors {
            let per: Vec<String> = r
                .actors
                .iter()
                .map(|(id, seg, ds, st, dt)| format!("{id}: {seg} / {ds}, {st} / {dt}"))
                .collect();
            let check = match &r.check {
                Ok(n) => format!("yes ({n} segments)"),
                Err(e) => format!("**no**: {e}"),
            };
            let warn = if r.warnings > 0 {
                format!("; {} warnings in the actors' logs", r.warnings)
            } else {
                String::new()
            };
            let _ = writeln!(
                s,
                "| {} | {:.0} | {:.0} | {:.2} | {:.0} | {:.2} | {:.0} | {} | {check}{warn} |",
                r.transport.name(),
                r.segments_per_s,
                r.steps_per_s,
                r.replay_cores,
                r.replay_us_per_segment,
                r.actor_cores,
                r.steps_per_s / r.actor_cores.max(1e-9),
                per.join("; "),
            );
        }
        let shm = actors.iter().find(|r| r.transport == Transport::Shm);
        let tls = actors.iter().find(|r| r.transport == Transport::GrpcTls);
        if let (Some(shm), Some(tls)) = (shm, tls) {
            let ratio = tls.segments_per_s / shm.segments_per_s;
            let clean = shm.check.is_ok() && tls.check.is_ok();
            let _ = writeln!(
                s,
                "\ngRPC with TLS / shared memory, same actor count, same run: **{ratio:.2}x** \
                 segments/s ({:.2}x steps/s); goal >= 0.8x with none lost or duplicated: **{}**.",
                tls.steps_per_s / shm.steps_per_s,
                if ratio >= 0.8 && clean {
                    "met"
                } else {
                    "not met"
                }
            );
        }
    }
    let _ = write!(s, "{END}");
    s
}

const TEMPLATE: &str = "# Scale benchmark\n\n\
How many actors one replay service takes in.\n\n\
<!-- scale-bench:begin -->\n<!-- scale-bench:end -->\n";

/// Refuses settings that would measure nothing or divide by zero, before anything starts.
fn check_args(args: &Args) -> Result<(), Error> {
    let positive = |name: &str, v: f64| -> Result<(), Error> {
        if v.is_finite() && v > 0.0 {
            Ok(())
        } else {
            Err(
                format!("--{name} must be a positive number of seconds or segments/s, got {v}")
                    .into(),
            )
        }
    };
    if args.n.is_empty() || args.n.contains(&0) {
        return Err(format!("--n needs actor counts of at least 1, got {:?}", args.n).into());
    }
    positive("rate", args.rate)?;
    positive("seconds", args.seconds)?;
    if !(args.warmup.is_finite() && args.warmup >= 0.0) {
        return Err(format!("--warmup must be 0 or more seconds, got {}", args.warmup).into());
    }
    if args.actors > 0 {
        positive("actor-seconds", args.actor_seconds)?;
    }
    for (name, v) in [
        ("insert-batch", args.insert_batch),
        ("insert-buffer", args.insert_buffer),
        ("load-threads", args.load_threads),
        ("actor-threads", args.actor_threads),
        ("actor-envs", args.actor_envs),
        ("actor-segment-len", args.actor_segment_len),
    ] {
        if v == 0 {
            return Err(format!("--{name} must be at least 1").into());
        }
    }
    Ok(())
}

fn main() -> Result<(), Error> {
    set_log_level(LogLevel::Error);
    let mut args = Args::parse();
    // saturation is read off in increasing N
    args.n.sort_unstable();
    args.n.dedup();
    match args.role {
        Role::Replay => return replay_main(&args),
        Role::Policy => return policy_main(),
        Role::LoadGrpc => return load_grpc_main(&args),
        Role::LoadShm => return load_shm_main(&args),
        Role::Main => {}
    }
    check_args(&args)?;
    let needs_tls = args.transports.contains(&Transport::GrpcTls) || args.actors > 0;
    let tls = needs_tls.then(|| TlsFiles::get(&args)).transpose()?;
    if let Some(t) = &tls {
        // SAFETY: no other thread exists yet (the runtime starts below), so nothing reads the
        // environment meanwhile. With the CA set, this process dials `https://` addresses with
        // TLS; it names the scheme of every address it dials, and each child gets its own TLS
        // variables (Ctx::tls_env).
        unsafe { std::env::set_var("MSCV_TLS_CA", t.file("ca.pem")) };
    }
    let machine = machine();
    println!("machine: {machine}");
    let before = cpu_jiffies();
    // one worker that runs on its own: the Stats connections' tasks must progress between
    // calls (a connection left unpolled holds up replay's graceful shutdown)
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()?;
    let ctx = Ctx {
        pid: std::process::id(),
        exe: std::env::current_exe()?,
        rt,
        tls,
        args: args.clone(),
    };
    let idle = idle_replay_cores(&ctx, 2.0)?;
    println!("replay idle: {idle:.3} cores");
    let mut points = Vec::new();
    let mut skipped = Vec::new();
    let mut idx = 0;
    for &t in &args.transports {
        let mut skip = Vec::new();
        for &n in &args.n {
            if t == Transport::Shm && n > args.shm_max {
                skip.push(n.to_string());
                continue;
            }
            idx += 1;
            let p = run_point(&ctx, t, n, idx)?;
            println!(
                "{} N={n}: offered {:.0}/s, sent {:.0}/s, accepted {:.0}/s; replay {:.2} cores, \
                 {:.0} us/segment; load {:.2} cores; p50 {:.2} ms, p99 {:.2} ms; check {:?}",
                t.name(),
                p.offered,
                p.sent,
                p.accepted,
                p.replay_cores,
                p.replay_us_per_segment,
                p.load_cores,
                p.p50_ms,
                p.p99_ms,
                p.check
            );
            points.push(p);
        }
        if !skip.is_empty() {
            skipped.push(format!(
                "Not run over shared memory (above `--shm-max {}`: a host runs one \
                 shared-memory actor per core): N = {}.",
                args.shm_max,
                skip.join(", ")
            ));
        }
    }
    let mut actor_runs = Vec::new();
    if args.actors > 0 {
        for (i, t) in [Transport::Shm, Transport::GrpcTls].into_iter().enumerate() {
            let r = actor_run(&ctx, t, i)?;
            println!(
                "real actors, {}: {:.0} segments/s, {:.0} steps/s; replay {:.2} cores; actors \
                 {:.2} cores; check {:?}",
                t.name(),
                r.segments_per_s,
                r.steps_per_s,
                r.replay_cores,
                r.actor_cores,
                r.check
            );
            actor_runs.push(r);
        }
    }
    remove_prefix_counter(&ctx.prefix());
    if let Some(t) = &ctx.tls
        && t.made
    {
        let _ = std::fs::remove_dir_all(&t.dir);
    }
    let cpu = cpu_during(before);
    println!("{cpu}");
    mscv_metrics::replace_marked_block(
        Path::new(&args.out),
        BEGIN,
        END,
        &report(&args, &machine, &cpu, idle, &points, &skipped, &actor_runs),
        TEMPLATE,
    )?;
    let out =
        std::fs::canonicalize(&args.out).map_or(args.out.clone(), |p| p.display().to_string());
    println!("wrote {out}");
    Ok(())
}
