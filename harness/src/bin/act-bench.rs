//! `Act` requests per second and latency against the learner's real `PolicyService` on
//! loopback. The server is this binary started again (`--role server`): a `PolicyState` with a
//! freshly initialised Hopper-v5 policy (the default 64x64 network) behind `service::serve`, on a
//! two-worker runtime like the learner's. This process is the client. Writes its results into
//! `--out` between markers, leaving the rest of the file alone.
//!
//! ```text
//! cargo run --release -p mscv-harness --bin act-bench -- --help
//! ```

use std::fmt::Write as _;
use std::io::{BufRead, BufReader, Read};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use clap::{Parser, ValueEnum};
use mscv_algo::{AlgoConfig, Learner, PolicyInference, PolicySnapshot};
use mscv_learner::service::{self, PolicyState};
use mscv_proto::client::{self, BearerToken, PolicyClient};
use mscv_proto::v1;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tokio::sync::mpsc;

const ENV: &str = "Hopper-v5";
const OBS: usize = 11;
const ACT: usize = 3;

const BEGIN: &str = "<!-- act-bench:begin -->";
const END: &str = "<!-- act-bench:end -->";

type Error = Box<dyn std::error::Error + Send + Sync>;

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Role {
    /// Starts the server, runs every phase as the client, writes the report.
    Main,
    /// The `PolicyService` (started by `main`); serves until its stdin closes.
    Server,
}

/// `Act` benchmark: closed-loop requests per second at several concurrencies, then an open-loop
/// run at a fixed request rate, each for deterministic and sampled actions, batch of one Hopper
/// observation, against the learner's `PolicyService` on 127.0.0.1 in a second process.
#[derive(Debug, Clone, Parser)]
#[command(name = "act-bench")]
struct Args {
    /// Seconds per closed-loop phase.
    #[arg(long, default_value_t = 3.0)]
    closed_secs: f64,
    /// Requests in flight in the closed-loop phases, one phase per value.
    #[arg(long, value_delimiter = ',', default_value = "1,8")]
    concurrency: Vec<usize>,
    /// Request rates of the open-loop phases, per second, one phase per value and mode.
    #[arg(long, value_delimiter = ',', default_value = "10000")]
    rate: Vec<f64>,
    /// Seconds per open-loop phase.
    #[arg(long, default_value_t = 5.0)]
    open_secs: f64,
    /// Worker threads of the client's runtime.
    #[arg(long, default_value_t = 2)]
    client_threads: usize,
    /// Worker threads of the server's runtime (the learner's is 2).
    #[arg(long, default_value_t = 2)]
    server_threads: usize,
    /// Serving targets, one set of phases each: 0 is the learner's `PolicyService` itself, N
    /// is N `policy-server` replicas following it, the client spreading its requests over
    /// them round robin (e.g. `0,1,2`).
    #[arg(long, value_delimiter = ',', default_value = "0")]
    replicas: Vec<usize>,
    /// CPUs the server processes (learner and replicas) run on, as `taskset -c` takes them
    /// (e.g. `0`); unset: wherever the scheduler puts them.
    #[arg(long)]
    server_cpus: Option<String>,
    /// CPUs this client process runs on (e.g. `1`); unset: anywhere.
    #[arg(long)]
    client_cpus: Option<String>,
    /// The report to update (created if missing).
    #[arg(long, default_value = concat!(env!("CARGO_MANIFEST_DIR"), "/../docs/bench-act.md"))]
    out: String,
    #[arg(long, value_enum, default_value_t = Role::Main, hide = true)]
    role: Role,
}

fn policy() -> Result<PolicySnapshot, Error> {
    let learner = Learner::new(AlgoConfig::default(), OBS, ACT, 1)?;
    Ok(learner.snapshot()?)
}

/// One plausible Hopper observation.
fn observation() -> Vec<f32> {
    (0..OBS).map(|i| ((i as f32) * 0.37).sin()).collect()
}

fn request(deterministic: bool) -> v1::ActRequest {
    v1::ActRequest {
        obs: observation(),
        batch_size: 1,
        deterministic,
        version: None,
        // fresh randomness per call, as a client acting for real would ask
        seed: None,
    }
}

fn server_main(args: &Args) -> Result<(), Error> {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(args.server_threads)
        .enable_all()
        .build()?;
    rt.block_on(async {
        let state = PolicyState::new(ENV, "trpo", &policy()?, 4)?;
        let listener = mscv_proto::bind(None, 0).await?;
        println!("addr {}", listener.local_addr()?);
        // the parent closes our stdin to stop us, also when it dies
        let stopped = tokio::task::spawn_blocking(|| {
            let mut sink = Vec::new();
            let _ = std::io::stdin().read_to_end(&mut sink);
        });
        service::serve(state, mscv_proto::Auth::new(None)?, listener, async {
            let _ = stopped.await;
        })
        .await?;
        Ok(())
    })
}

struct ServerProcess {
    child: std::process::Child,
    addr: String,
}

/// `program`, under `taskset -c cpus` when given.
fn pinned(program: &std::path::Path, cpus: &Option<String>) -> Command {
    match cpus {
        Some(c) => {
            let mut cmd = Command::new("taskset");
            cmd.arg("-c").arg(c).arg(program);
            cmd
        }
        None => Command::new(program),
    }
}

impl ServerProcess {
    fn start(args: &Args) -> Result<ServerProcess, Error> {
        let mut child = pinned(&std::env::current_exe()?, &args.server_cpus)
            .args(["--role", "server", "--server-threads"])
            .arg(args.server_threads.to_string())
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .spawn()?;
        let stdout = child.stdout.take().ok_or("no server stdout")?;
        let addr = BufReader::new(stdout)
            .lines()
            .map_while(Result::ok)
            .find_map(|l| l.strip_prefix("addr ").map(String::from))
            .ok_or("server printed no address")?;
        Ok(ServerProcess { child, addr })
    }

    fn stop(mut self) -> Result<(), Error> {
        drop(self.child.stdin.take());
        let status = self.child.wait()?;
        if !status.success() {
            return Err(format!("server exited with {status}").into());
        }
        Ok(())
    }
}

/// A `policy-server` replica (the binary next to this one) following `upstream`; its address
/// read from its log line "serving addr=...".
struct Replica {
    child: std::process::Child,
    addr: String,
}

impl Replica {
    fn start(args: &Args, upstream: &str) -> Result<Replica, Error> {
        let exe = std::env::current_exe()?;
        let program = exe.with_file_name("policy-server");
        if !program.is_file() {
            return Err(format!(
                "{} is missing: cargo build --release -p mscv-learner --bin policy-server",
                program.display()
            )
            .into());
        }
        let mut child = pinned(&program, &args.server_cpus)
            .args(["--upstream", upstream, "--listen", "127.0.0.1:0"])
            .env("NO_COLOR", "1")
            .env("RUST_LOG", "info")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()?;
        let stderr = child.stderr.take().ok_or("no replica stderr")?;
        let mut lines = BufReader::new(stderr).lines();
        let addr = lines
            .by_ref()
            .map_while(Result::ok)
            .find_map(|l| {
                let i = l.find("serving addr=Some(")? + "serving addr=Some(".len();
                Some(l[i..].split(')').next()?.to_string())
            })
            .ok_or("the replica printed no address")?;
        // keep draining its log so that it never blocks on a full pipe
        std::thread::spawn(move || for _ in lines {});
        Ok(Replica { child, addr })
    }

    fn stop(mut self) -> Result<(), Error> {
        // SAFETY: kill(2) on our own child's pid
        unsafe {
            libc::kill(self.child.id() as libc::pid_t, libc::SIGTERM);
        }
        let status = self.child.wait()?;
        if !status.success() {
            return Err(format!("replica exited with {status}").into());
        }
        Ok(())
    }
}

/// Pins this process (and the threads it starts afterwards) to `cpus` (`0`, `1-2`, `0,3`).
fn pin_self(cpus: &str) -> Result<(), Error> {
    // SAFETY: a zeroed cpu_set_t is the empty set; CPU_SET writes within it
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    for part in cpus.split(',') {
        let (a, b) = match part.split_once('-') {
            Some((a, b)) => (a.trim().parse::<usize>()?, b.trim().parse::<usize>()?),
            None => {
                let c = part.trim().parse::<usize>()?;
                (c, c)
            }
        };
        for c in a..=b {
            unsafe { libc::CPU_SET(c, &mut set) };
        }
    }
    // SAFETY: the set lives across the call
    let rc = unsafe { libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) };
    if rc != 0 {
        return Err(format!(
            "sched_setaffinity({cpus}): {}",
            std::io::Error::last_os_error()
        )
        .into());
    }
    Ok(())
}

fn percentile(v: &mut [u64], q: f64) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    v.sort_unstable();
    v[((v.len() - 1) as f64 * q).round() as usize] as f64 / 1e3
}

/// Latencies in microseconds.
struct Quantiles {
    p50: f64,
    p99: f64,
    p999: f64,
    max: f64,
}

impl Quantiles {
    fn of(ns: &mut [u64]) -> Quantiles {
        Quantiles {
            p50: percentile(ns, 0.50),
            p99: percentile(ns, 0.99),
            p999: percentile(ns, 0.999),
            max: percentile(ns, 1.0),
        }
    }
}

/// The same work the server does per call, without gRPC: clone the decoded policy (as
/// `act_with` does), one forward pass or sample. The reference every gRPC number is divided by.
fn in_process(deterministic: bool, secs: f64) -> Result<(f64, Quantiles), Error> {
    let base = PolicyInference::new(&policy()?)?;
    let obs = observation();
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let (mut actions, mut noise) = (vec![0.0; ACT], vec![0.0; ACT]);
    let mut ns = Vec::new();
    let start = Instant::now();
    while start.elapsed().as_secs_f64() < secs {
        let t = Instant::now();
        let mut p = base.clone();
        if deterministic {
            p.mean(&obs, &mut actions);
            std::hint::black_box(p.log_prob(&obs, &actions));
        } else {
            std::hint::black_box(p.sample(&obs, &mut rng, &mut actions, &mut noise));
        }
        std::hint::black_box(&actions);
        ns.push(t.elapsed().as_nanos() as u64);
    }
    let rate = ns.len() as f64 / start.elapsed().as_secs_f64();
    Ok((rate, Quantiles::of(&mut ns)))
}

async fn connect(addr: &str) -> Result<PolicyClient, Error> {
    let channel = client::connect(addr).await?;
    Ok(client::policy_client(channel, BearerToken::default()))
}

/// One connection per address, each warmed (the connection and the server's first-call
/// paths) with 200 calls.
async fn warm_clients(addrs: &[String], deterministic: bool) -> Result<Vec<PolicyClient>, Error> {
    let mut clients = Vec::new();
    for addr in addrs {
        let c = connect(addr).await?;
        for _ in 0..200 {
            c.clone().act(request(deterministic)).await?;
        }
        clients.push(c);
    }
    Ok(clients)
}

struct Closed {
    requests: usize,
    errors: usize,
    rate: f64,
    q: Quantiles,
}

/// `concurrency` tasks, each sending its next request when the last one answered, on one
/// connection (as one client process would).
async fn closed_loop(
    addrs: &[String],
    deterministic: bool,
    concurrency: usize,
    secs: f64,
) -> Result<Closed, Error> {
    let clients = warm_clients(addrs, deterministic).await?;
    let start = Instant::now();
    let until = start + Duration::from_secs_f64(secs);
    let mut tasks = Vec::new();
    for i in 0..concurrency {
        let mut c = clients[i % clients.len()].clone();
        tasks.push(tokio::spawn(async move {
            let (mut ns, mut errors) = (Vec::new(), 0usize);
            while Instant::now() < until {
                let t = Instant::now();
                match c.act(request(deterministic)).await {
                    Ok(_) => ns.push(t.elapsed().as_nanos() as u64),
                    Err(_) => errors += 1,
                }
            }
            (ns, errors)
        }));
    }
    let (mut ns, mut errors) = (Vec::new(), 0);
    for t in tasks {
        let (n, e) = t.await?;
        ns.extend(n);
        errors += e;
    }
    let elapsed = start.elapsed().as_secs_f64();
    Ok(Closed {
        requests: ns.len(),
        errors,
        rate: ns.len() as f64 / elapsed,
        q: Quantiles::of(&mut ns),
    })
}

struct Open {
    sent: usize,
    answered: usize,
    errors: usize,
    achieved: f64,
    /// From the scheduled send time, so a late send counts against the server (no coordinated
    /// omission).
    q: Quantiles,
    /// From the actual send time.
    q_sent: Quantiles,
    late_sends: usize,
    /// The scheduler thread's worst lateness: how long this process went without the CPU.
    max_late_us: f64,
}

/// Requests at fixed times `start + i / rate`, whatever the answers do: a scheduler thread
/// sleeps to each due time and spawns the call onto the runtime.
fn open_loop(
    rt: &tokio::runtime::Runtime,
    addrs: &[String],
    deterministic: bool,
    rate: f64,
    secs: f64,
) -> Result<Open, Error> {
    let clients = rt.block_on(warm_clients(addrs, deterministic))?;
    let (tx, mut rx) = mpsc::unbounded_channel::<(u64, u64, bool)>();
    let n = (rate * secs).round() as usize;
    let period = Duration::from_secs_f64(1.0 / rate);
    let handle = rt.handle().clone();
    let start = Instant::now() + Duration::from_millis(10);
    let (mut late_sends, mut max_late) = (0, Duration::ZERO);
    for i in 0..n {
        let due = start + period * i as u32;
        let now = Instant::now();
        match due.checked_duration_since(now) {
            Some(wait) => std::thread::sleep(wait),
            // more than one period behind the schedule
            None if now - due > period => {
                late_sends += 1;
                max_late = max_late.max(now - due);
            }
            None => {}
        }
        let (mut c, tx) = (clients[i % clients.len()].clone(), tx.clone());
        handle.spawn(async move {
            let sent = Instant::now();
            let ok = c.act(request(deterministic)).await.is_ok();
            let done = Instant::now();
            let _ = tx.send((
                (done - due).as_nanos() as u64,
                (done - sent).as_nanos() as u64,
                ok,
            ));
        });
    }
    let sending = start.elapsed().as_secs_f64();
    drop(tx);
    let (mut from_due, mut from_sent, mut errors) = (Vec::new(), Vec::new(), 0);
    rt.block_on(async {
        while let Ok(Some((d, s, ok))) =
            tokio::time::timeout(Duration::from_secs(30), rx.recv()).await
        {
            if ok {
                from_due.push(d);
                from_sent.push(s);
            } else {
                errors += 1;
            }
        }
    });
    Ok(Open {
        sent: n,
        answered: from_due.len(),
        errors,
        achieved: n as f64 / sending,
        q: Quantiles::of(&mut from_due),
        q_sent: Quantiles::of(&mut from_sent),
        late_sends,
        max_late_us: max_late.as_secs_f64() * 1e6,
    })
}

fn target_name(replicas: usize) -> String {
    match replicas {
        0 => "learner".into(),
        1 => "1 replica".into(),
        n => format!("{n} replicas"),
    }
}

fn loadavg() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_else(|_| "unknown".into())
}

fn machine() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| {
            t.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split_once(':'))
                .map(|(_, v)| v.trim().to_string())
        })
        .unwrap_or_else(|| "unknown cpu".into());
    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    format!("{cpu}, {cores} cores")
}

fn mode(deterministic: bool) -> &'static str {
    if deterministic {
        "deterministic"
    } else {
        "sampled"
    }
}

fn main() -> Result<(), Error> {
    let args = Args::parse();
    if args.role == Role::Server {
        return server_main(&args);
    }
    if let Some(cpus) = &args.client_cpus {
        pin_self(cpus)?;
    }
    let load_before = loadavg();
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(args.client_threads)
        .enable_all()
        .build()?;
    let server = ServerProcess::start(&args)?;
    println!("server at {}, load average {load_before}", server.addr);

    let mut reference = Vec::new();
    for det in [true, false] {
        let (rate, q) = in_process(det, 1.0)?;
        println!(
            "in process, {}: {rate:.0}/s, p50 {:.2} us, p99 {:.2} us",
            mode(det),
            q.p50,
            q.p99
        );
        reference.push((det, rate, q));
    }
    let mut closed = Vec::new();
    let mut open = Vec::new();
    for &n in &args.replicas {
        let replicas = (0..n)
            .map(|_| Replica::start(&args, &server.addr))
            .collect::<Result<Vec<_>, _>>()?;
        let addrs: Vec<String> = if n == 0 {
            vec![server.addr.clone()]
        } else {
            replicas.iter().map(|r| r.addr.clone()).collect()
        };
        let target = target_name(n);
        for det in [true, false] {
            for &conc in &args.concurrency {
                let r = rt.block_on(closed_loop(&addrs, det, conc, args.closed_secs))?;
                println!(
                    "{target}, closed loop, {}, {conc} in flight: {:.0} req/s, p50 {:.1} us, p99 {:.1} us, {} errors",
                    mode(det),
                    r.rate,
                    r.q.p50,
                    r.q.p99,
                    r.errors
                );
                closed.push((n, det, conc, r));
            }
        }
        for &rate in &args.rate {
            for det in [true, false] {
                let r = open_loop(&rt, &addrs, det, rate, args.open_secs)?;
                println!(
                    "{target}, open loop, {}, {rate:.0}/s: achieved {:.0}/s, p50 {:.1} us, p99 {:.1} us, p99.9 {:.1} us, max {:.1} us, {} errors, {} late sends (worst {:.1} ms)",
                    mode(det),
                    r.achieved,
                    r.q.p50,
                    r.q.p99,
                    r.q.p999,
                    r.q.max,
                    r.errors,
                    r.late_sends,
                    r.max_late_us / 1e3
                );
                open.push((n, rate, det, r));
            }
        }
        for r in replicas {
            r.stop()?;
        }
    }
    let load_after = loadavg();
    server.stop()?;

    let mut s = String::new();
    let _ = writeln!(s, "{BEGIN}");
    let _ = writeln!(
        s,
        "Written by the benchmark itself; edit outside the markers.\n\n\
         - command: `cargo run{} -p mscv-harness --bin act-bench -- --closed-secs {} \
         --concurrency {} --rate {} --open-secs {} --client-threads {} --server-threads {} \
         --replicas {}{}{} --out docs/bench-act.md`\n\
         - machine: {}; load average {load_before} before, {load_after} after\n\
         - server: the learner's `PolicyService` (`service::serve`) in a second process, \
         {} runtime workers, a fresh {ENV} policy (64x64 tanh, obs {OBS}, act {ACT}); client: \
         one HTTP/2 connection per target process, {} runtime workers, requests spread round \
         robin; all on 127.0.0.1; servers on CPUs {}, client on CPUs {}; a replica is a \
         `policy-server` process following the learner's WatchPolicy\n\
         - every request: batch of 1 observation, `seed` absent (fresh noise when sampled)\n\
         - reference: the server's per-call work in this process without gRPC (clone the \
         decoded policy, one forward pass or sample), measured in the same run\n",
        // the dev profile is optimized too, so the report must say which one ran
        if cfg!(debug_assertions) {
            ""
        } else {
            " --release"
        },
        args.closed_secs,
        args.concurrency
            .iter()
            .map(|c| c.to_string())
            .collect::<Vec<_>>()
            .join(","),
        args.rate
            .iter()
            .map(|r| r.to_string())
            .collect::<Vec<_>>()
            .join(","),
        args.open_secs,
        args.client_threads,
        args.server_threads,
        args.replicas
            .iter()
            .map(|r| r.to_string())
            .collect::<Vec<_>>()
            .join(","),
        args.server_cpus
            .as_ref()
            .map_or(String::new(), |c| format!(" --server-cpus {c}")),
        args.client_cpus
            .as_ref()
            .map_or(String::new(), |c| format!(" --client-cpus {c}")),
        machine(),
        args.server_threads,
        args.client_threads,
        args.server_cpus.as_deref().unwrap_or("any"),
        args.client_cpus.as_deref().unwrap_or("any"),
    );
    let _ = writeln!(
        s,
        "### Reference: the same work without gRPC\n\n\
         | mode | calls/s | p50 (us) | p99 (us) |\n|---|---:|---:|---:|"
    );
    for (det, rate, q) in &reference {
        let _ = writeln!(
            s,
            "| {} | {rate:.0} | {:.2} | {:.2} |",
            mode(*det),
            q.p50,
            q.p99
        );
    }
    let ref_p50 = |det: bool| {
        reference
            .iter()
            .find(|r| r.0 == det)
            .map_or(f64::NAN, |r| r.2.p50)
    };
    let _ = writeln!(
        s,
        "\n### Closed loop ({} s per row; each task sends its next request on the last answer)\n\n\
         | target | mode | in flight | requests | errors | req/s | p50 (us) | p99 (us) | p99.9 (us) | max (us) | p50 / reference p50 |\n\
         |---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
        args.closed_secs
    );
    for (n, det, conc, r) in &closed {
        let _ = writeln!(
            s,
            "| {} | {} | {conc} | {} | {} | {:.0} | {:.1} | {:.1} | {:.1} | {:.1} | {:.0}x |",
            target_name(*n),
            mode(*det),
            r.requests,
            r.errors,
            r.rate,
            r.q.p50,
            r.q.p99,
            r.q.p999,
            r.q.max,
            r.q.p50 / ref_p50(*det)
        );
    }
    let _ = writeln!(
        s,
        "\n### Open loop ({} s per row; goal: p99 under 1 ms at 10,000 requests/s)\n\n\
         Latency from each request's scheduled send time (a late send counts against the \
         service); in brackets from its actual send. A late send is one more than one period \
         behind its schedule; the worst lateness is how long the client went without the CPU.\n\n\
         | target | mode | rate (/s) | sent | answered | errors | achieved rate (/s) | late sends | worst lateness (ms) | p50 (us) | p99 (us) | p99.9 (us) | max (us) | p99 under 1 ms |\n\
         |---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|",
        args.open_secs
    );
    for (n, rate, det, r) in &open {
        let _ = writeln!(
            s,
            "| {} | {} | {rate:.0} | {} | {} | {} | {:.0} | {} | {:.1} | {:.1} ({:.1}) | {:.1} ({:.1}) | {:.1} ({:.1}) | {:.1} ({:.1}) | {} |",
            target_name(*n),
            mode(*det),
            r.sent,
            r.answered,
            r.errors,
            r.achieved,
            r.late_sends,
            r.max_late_us / 1e3,
            r.q.p50,
            r.q_sent.p50,
            r.q.p99,
            r.q_sent.p99,
            r.q.p999,
            r.q_sent.p999,
            r.q.max,
            r.q_sent.max,
            if r.q.p99 < 1000.0 { "yes" } else { "no" }
        );
    }
    let _ = write!(s, "{END}");
    mscv_metrics::replace_marked_block(
        std::path::Path::new(&args.out),
        BEGIN,
        END,
        &s,
        "# Act benchmark\n",
    )?;
    println!("wrote {}", args.out);
    Ok(())
}
