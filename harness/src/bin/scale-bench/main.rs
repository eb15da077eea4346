//! How many actors one replay service takes in: N synthetic actors, each a stream of
//! Hopper-shaped segments at a set rate, against one real replay service in its own process,
//! over iceoryx2 shared memory, gRPC `Insert` and gRPC `Insert` with TLS; then real `actor`
//! processes over shared memory against the same number over gRPC with TLS. Writes its results
//! into `docs/bench-scale.md`, between markers, leaving the rest of the file alone.
//!
//! ```text
//! cargo run --release -p mscv-harness --bin scale-bench -- --help
//! ```
//!
//! # Layout
//! The parent (`--role main`, this file) measures; every other role is this binary started
//! again as a child: `roles` (the replay service and a policy server), `load` (the synthetic
//! actors). On the parent's side, `procs` starts and watches the children, `points` measures
//! one synthetic point, `actors` one run of real actors, and `report` writes the markdown.

mod actors;
mod load;
mod points;
mod procs;
mod report;
mod roles;

use std::path::PathBuf;

use clap::{Parser, ValueEnum};
use iceoryx2::prelude::{LogLevel, set_log_level};
use mscv_actor::ActorConfig;
use mscv_harness::segment_bench::{self, cpu_during, cpu_jiffies, machine, remove_prefix_counter};

use actors::actor_run;
use load::{load_grpc_main, load_shm_main};
use points::run_point;
use procs::{Ctx, TlsFiles, idle_replay_cores};
use report::{BEGIN, END, TEMPLATE, report};
use roles::{policy_main, replay_main};

const ENV: &str = "Hopper-v5";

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
    segment_bench::write_report(
        &args.out,
        BEGIN,
        END,
        &report(&args, &machine, &cpu, idle, &points, &skipped, &actor_runs),
        TEMPLATE,
    )?;
    Ok(())
}
