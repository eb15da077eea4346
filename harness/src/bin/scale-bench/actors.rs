//! One run of real `actor` processes against a fresh replay service and policy server: their
//! rates and CPU over the measured seconds, and each actor's counts in replay's Stats against
//! what its log says it delivered.
//!
//! Apart from the synthetic points because real actors pace themselves and report through
//! their logs, so both the measurement and the check differ.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;

use crate::procs::{Ctx, Proc, ReplayProc, Sample, TlsSide, sample};
use crate::{Args, ENV, Error, Transport};

/// One run of real actors.
#[derive(Debug, Clone)]
pub(crate) struct ActorRun {
    pub(crate) transport: Transport,
    pub(crate) segments_per_s: f64,
    pub(crate) steps_per_s: f64,
    pub(crate) replay_us_per_segment: f64,
    pub(crate) replay_cores: f64,
    pub(crate) actor_cores: f64,
    /// (actor id, segments replay accepted, segments it delivered, steps accepted, steps taken)
    pub(crate) actors: Vec<(u32, u64, u64, u64, u64)>,
    pub(crate) check: Result<u64, String>,
    pub(crate) warnings: u64,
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

pub(crate) fn actor_run(ctx: &Ctx, transport: Transport, idx: usize) -> Result<ActorRun, Error> {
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
