//! What hostile clients cost a training run: `learner --actors 2` trained once untouched and
//! once under each flood of `mscv_harness::hostile`, every run for the same wall time after the
//! same warm-up, on the same machine, one after the other. Reports iterations per minute
//! against the untouched run's, and the largest resident memory of replay and the learner
//! against theirs (docs/bench-hostile.md).
//!
//! `hostile-bench --out docs/bench-hostile.md` (the binaries next to it: build with
//! `cargo build --release --workspace`).

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::Parser;
use mscv_harness::hostile::{self, Answers, Cluster, Holder};

#[derive(Parser, Debug)]
#[command(about = "Iterations per minute and memory of a training cluster under hostile clients")]
struct Args {
    /// Seconds each run trains after its warm-up, with the flood on (or none).
    #[arg(long, default_value_t = 90)]
    secs: u64,
    /// Iterations before the measured window starts (pretraining and the first batches).
    #[arg(long, default_value_t = 3)]
    warmup_iterations: u64,
    /// Scenarios to run, in order; `none` is the untouched reference (always run first).
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "getbatch,connections,watch,sampling,unread,act,spoof,version"
    )]
    scenarios: Vec<String>,
    /// The algorithm the cluster trains (mscv has every service to attack).
    #[arg(long, default_value = "mscv")]
    algo: String,
    /// Where the markdown report goes.
    #[arg(long)]
    out: Option<PathBuf>,
}

const CONFIG: &str = r#"env = "Hopper-v5"
seed = 0
iterations = 100000
batch_steps = 2000
checkpoint_every = 1000
eval_every = 0

[collect]
num_envs = 8
threads = 1

[cluster]
replay_port = 0
model_port = 0
stop_grace_secs = 5
"#;

fn bin(name: &str) -> Result<PathBuf> {
    let exe = std::env::current_exe()?;
    let p = exe.parent().context("exe dir")?.join(name);
    if !p.is_file() {
        bail!(
            "{} not found: cargo build --release --workspace",
            p.display()
        );
    }
    Ok(p)
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free port")
}

struct Run {
    child: Child,
    cluster: Cluster,
    dir: tempdir::Dir,
}

mod tempdir {
    /// A scratch run directory, removed on drop.
    pub struct Dir(pub std::path::PathBuf);
    impl Drop for Dir {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }
}

fn start(algo: &str) -> Result<Run> {
    let dir = std::env::temp_dir().join(format!(
        "hostile-bench-{}-{}",
        std::process::id(),
        free_port()
    ));
    std::fs::create_dir_all(&dir)?;
    let (lp, rp, mp) = (free_port(), free_port(), free_port());
    let config = format!("algo = \"{algo}\"\n{CONFIG}")
        .replace(
            "replay_port = 0",
            &format!("learner_port = {lp}\nreplay_port = {rp}"),
        )
        .replace("model_port = 0", &format!("model_port = {mp}"));
    let cfg = dir.join("config.toml");
    std::fs::write(&cfg, config)?;
    let log = std::fs::File::create(dir.join("learner.stderr"))?;
    let child = Command::new(bin("learner")?)
        .arg("--config")
        .arg(&cfg)
        .arg("--run-dir")
        .arg(dir.join("run"))
        .args(["--actors", "2", "--no-progress"])
        .env_remove("MSCV_TOKEN")
        .env("NO_COLOR", "1")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(log)
        .spawn()?;
    let cluster = Cluster::local(&dir.join("run"), lp, rp, (algo == "mscv").then_some(mp));
    Ok(Run {
        child,
        cluster,
        dir: tempdir::Dir(dir),
    })
}

fn stop(mut run: Run) {
    // SAFETY: kill(2) with our own child's pid
    unsafe {
        libc::kill(run.child.id() as libc::pid_t, libc::SIGTERM);
    }
    let _ = run.child.wait();
}

/// The pids of the learner's children, by their program name.
fn child_pid(parent: u32, name: &str) -> Option<u32> {
    for entry in std::fs::read_dir("/proc").ok()?.flatten() {
        let Ok(pid) = entry.file_name().to_string_lossy().parse::<u32>() else {
            continue;
        };
        let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else {
            continue;
        };
        let Some(close) = stat.rfind(')') else {
            continue;
        };
        let comm = &stat[stat.find('(').map_or(0, |i| i + 1)..close];
        let ppid: Option<u32> = stat[close + 1..]
            .split_whitespace()
            .nth(1)
            .and_then(|p| p.parse().ok());
        if ppid == Some(parent) && comm == name {
            return Some(pid);
        }
    }
    None
}

struct Measured {
    scenario: String,
    iterations: u64,
    per_minute: f64,
    learner_rss: u64,
    replay_rss: u64,
    answers: Answers,
}

fn iteration(rt: &tokio::runtime::Runtime, c: &Cluster) -> u64 {
    rt.block_on(hostile::status(c)).map_or(0, |s| s.iteration)
}

fn measure(args: &Args, scenario: &str) -> Result<Measured> {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    let run = start(&args.algo)?;
    let c = run.cluster.clone();
    let warm = Instant::now();
    while iteration(&rt, &c) < args.warmup_iterations {
        if warm.elapsed() > Duration::from_secs(600) {
            bail!(
                "no {} iterations in 600 s: {}",
                args.warmup_iterations,
                std::fs::read_to_string(run.dir.0.join("learner.stderr")).unwrap_or_default()
            );
        }
        std::thread::sleep(Duration::from_millis(500));
    }
    let learner_pid = run.child.id();
    let replay_pid = child_pid(learner_pid, "replay").context("replay's pid")?;
    let window = Duration::from_secs(args.secs);
    let from = iteration(&rt, &c);
    let start = Instant::now();
    let elsewhere: std::net::IpAddr = "127.0.0.2".parse()?;
    let flood = {
        let (c, scenario) = (c.clone(), scenario.to_string());
        let handle = rt.handle().clone();
        std::thread::spawn(move || {
            handle.block_on(async move {
                match scenario.as_str() {
                    "none" => {
                        tokio::time::sleep(window).await;
                        Answers::default()
                    }
                    "getbatch" => hostile::getbatch_flood(&c, Holder::Stranger, window).await,
                    "connections" => {
                        let mut a = Answers::default();
                        let end = Instant::now() + window;
                        while Instant::now() < end {
                            let (held, closed) = hostile::silent_connections(
                                &c.replay,
                                elsewhere,
                                400,
                                Duration::from_secs(2),
                            )
                            .await;
                            for _ in 0..held {
                                a.add(Ok(()));
                            }
                            for _ in 0..closed {
                                a.add(Err(tonic::Status::unavailable("closed by the server")));
                            }
                        }
                        a
                    }
                    "watch" => hostile::watch_flood(&c, Some(elsewhere), 8, 2000, window).await,
                    // from another address: from the trainer's own, the flood would share (and
                    // fill) the places replay keeps per address, starving the real trainer
                    "sampling" => {
                        hostile::sampling_flood(
                            &c,
                            Holder::Trainer,
                            Some(elsewhere),
                            8,
                            50_000,
                            8,
                            window,
                        )
                        .await
                    }
                    // calls for 14 MB answers that are never read, renewed every 10 s
                    "unread" => {
                        let request =
                            prost::Message::encode_to_vec(&mscv_proto::v1::SampleWindowsRequest {
                                count: 50_000,
                                k: 4,
                                seed: Some(2),
                                min_policy_version: None,
                            });
                        let mut a = Answers::default();
                        let end = Instant::now() + window;
                        while Instant::now() < end {
                            let got = hostile::slow_readers(
                                &c,
                                hostile::RawCall {
                                    addr: &c.replay,
                                    path: "/mscv.v1.ReplayService/SampleWindows",
                                    request: request.clone(),
                                },
                                Holder::Trainer,
                                Some(elsewhere),
                                12,
                                Duration::from_secs(10),
                            )
                            .await;
                            for (k, v) in got.by_code {
                                *a.by_code.entry(k).or_insert(0) += v;
                            }
                            for (k, v) in got.messages {
                                a.messages.entry(k).or_insert(v);
                            }
                        }
                        a
                    }
                    // the model trainer's own model republished as 2^64-1, over and over
                    "version" => {
                        let mut a = Answers::default();
                        let end = Instant::now() + window;
                        while Instant::now() < end {
                            a.add(hostile::republish_model(&c, Holder::Trainer, u64::MAX).await);
                            tokio::time::sleep(Duration::from_millis(100)).await;
                        }
                        a
                    }
                    "act" => hostile::act_flood(&c, 32, 4096, 11, window).await,
                    "spoof" => {
                        let mut a = Answers::default();
                        let end = Instant::now() + window;
                        let mut seq = 0;
                        while Instant::now() < end {
                            let v = hostile::status(&c).await.map_or(0, |s| s.policy_version);
                            let id = if seq % 2 == 0 { 0 } else { 1 };
                            let r = hostile::insert_one(
                                &c,
                                Holder::RemoteActor,
                                hostile::segment(v, id, u64::MAX - seq, 11, 3),
                            )
                            .await
                            .map(|_| ());
                            a.add(r);
                            seq += 1;
                        }
                        a
                    }
                    other => {
                        let mut a = Answers::default();
                        a.add(Err(tonic::Status::invalid_argument(format!(
                            "unknown scenario {other}"
                        ))));
                        a
                    }
                }
            })
        })
    };
    let (mut learner_rss, mut replay_rss) = (0, 0);
    while start.elapsed() < window {
        learner_rss = learner_rss.max(hostile::resident_bytes(learner_pid).unwrap_or(0));
        replay_rss = replay_rss.max(hostile::resident_bytes(replay_pid).unwrap_or(0));
        std::thread::sleep(Duration::from_millis(500));
    }
    let to = iteration(&rt, &c);
    let elapsed = start.elapsed();
    let answers = flood
        .join()
        .map_err(|_| anyhow::anyhow!("flood panicked"))?;
    stop(run);
    let iterations = to.saturating_sub(from);
    Ok(Measured {
        scenario: scenario.to_string(),
        iterations,
        per_minute: iterations as f64 * 60.0 / elapsed.as_secs_f64(),
        learner_rss,
        replay_rss,
        answers,
    })
}

fn report(args: &Args, rows: &[Measured]) -> String {
    let base = &rows[0];
    let mib = |b: u64| b as f64 / (1 << 20) as f64;
    let mut s = String::new();
    s.push_str("# What hostile clients cost a training run\n\n");
    s.push_str(&format!(
        "`hostile-bench --secs {} --warmup-iterations {} --algo {} --scenarios {}`: \
         `learner --actors 2` (Hopper-v5, batches of 2000 steps) untouched, then under each \
         flood, each run for {} s after {} iterations of warm-up, one after the other on this \
         machine ({} cores). Iterations per minute against the untouched run, and the largest \
         resident memory of the learner and replay seen during the window.\n\n",
        args.secs,
        args.warmup_iterations,
        args.algo,
        args.scenarios.join(","),
        args.secs,
        args.warmup_iterations,
        std::thread::available_parallelism().map_or(0, |n| n.get()),
    ));
    s.push_str("| scenario | iterations | per minute | vs untouched | learner RSS MiB | vs | replay RSS MiB | vs | answers |\n|---|---|---|---|---|---|---|---|---|\n");
    for r in rows {
        let answers: Vec<String> = r
            .answers
            .by_code
            .iter()
            .map(|(k, v)| format!("{k} {v}"))
            .collect();
        s.push_str(&format!(
            "| {} | {} | {:.1} | {:.2} | {:.0} | {:.2} | {:.0} | {:.2} | {} |\n",
            r.scenario,
            r.iterations,
            r.per_minute,
            r.per_minute / base.per_minute.max(1e-9),
            mib(r.learner_rss),
            r.learner_rss as f64 / base.learner_rss.max(1) as f64,
            mib(r.replay_rss),
            r.replay_rss as f64 / base.replay_rss.max(1) as f64,
            answers.join(", "),
        ));
    }
    s.push_str(
        "\nScenarios: `getbatch` a stranger's GetBatch loop of the current version; `connections` \
         400 silent TCP connections to replay from another address, again every 2 s; `watch` \
         2000 WatchPolicy streams on 8 connections; `sampling` 8 clients with the model \
         trainer's credential, from another address, asking for 50,000 windows of 8 steps each \
         (over replay's 32 MiB answer cap), in a loop; `unread` 12 calls for 14 MB answers from \
         one address that never reads them, renewed every 10 s; `act` 32 clients calling Act \
         with 4096 observations each, in a loop; `version` the model trainer's own model \
         republished as version 2^64-1, 10 times a second; `spoof` a remote actor's token \
         inserting under the local actors' ids with sequence numbers near 2^64.\n",
    );
    s
}

fn main() -> Result<()> {
    let args = Args::parse();
    let mut scenarios = vec!["none".to_string()];
    scenarios.extend(args.scenarios.iter().filter(|s| *s != "none").cloned());
    let mut rows = Vec::new();
    for s in &scenarios {
        eprintln!("hostile-bench: {s}");
        let m = measure(&args, s)?;
        eprintln!(
            "hostile-bench: {s}: {} iterations, {:.1}/min, learner {} MiB, replay {} MiB, {:?}",
            m.iterations,
            m.per_minute,
            m.learner_rss >> 20,
            m.replay_rss >> 20,
            m.answers.by_code
        );
        rows.push(m);
    }
    let text = report(&args, &rows);
    print!("{text}");
    if let Some(out) = &args.out {
        write(out, &text)?;
    }
    Ok(())
}

fn write(path: &Path, text: &str) -> Result<()> {
    if let Some(d) = path.parent() {
        std::fs::create_dir_all(d)?;
    }
    std::fs::write(path, text)?;
    Ok(())
}
