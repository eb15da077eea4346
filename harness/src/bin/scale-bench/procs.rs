//! The parent's handle on its children: [`Proc`] (a child whose stdout lines arrive on a
//! channel and whose stdin, closed, stops it), the TLS files and variables each child gets,
//! [`ReplayProc`] with its Stats connection, and CPU samples from /proc.
//!
//! Process plumbing shared by the synthetic points and the real-actor runs, kept out of both
//! so that each reads as a measurement.

use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::time::{Duration, Instant};

use mscv_proto::client::{self, BearerToken, ReplayClient};
use mscv_proto::v1;
use tokio::runtime::Runtime;

use crate::{Args, Error};

/// The TLS variables of `mscv_runtime::tls`; every child gets exactly the ones it needs.
const TLS_VARS: [&str; 4] = [
    "MSCV_TLS_CERT",
    "MSCV_TLS_KEY",
    "MSCV_TLS_CA",
    "MSCV_TLS_DOMAIN",
];

/// A child process whose stdout lines arrive on a channel and whose stdin, when closed, stops it.
pub(crate) struct Proc {
    name: String,
    child: Child,
    stdin: Option<ChildStdin>,
    lines: Receiver<String>,
}

impl Proc {
    pub(crate) fn spawn(name: &str, mut cmd: Command) -> Result<Proc, Error> {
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
    pub(crate) fn expect(&mut self, prefix: &str, timeout: Duration) -> Result<String, Error> {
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

    pub(crate) fn pid(&self) -> u32 {
        self.child.id()
    }

    /// Closes stdin and waits; kills it after `timeout`.
    pub(crate) fn stop(mut self, timeout: Duration) -> Result<(), Error> {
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
pub(crate) struct TlsFiles {
    pub(crate) dir: PathBuf,
    /// Made for this run (and removed after it).
    pub(crate) made: bool,
}

impl TlsFiles {
    pub(crate) fn get(args: &Args) -> Result<TlsFiles, Error> {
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

    pub(crate) fn file(&self, name: &str) -> PathBuf {
        self.dir.join(name)
    }
}

/// What the parent knows for every child it starts.
pub(crate) struct Ctx {
    pub(crate) args: Args,
    pub(crate) pid: u32,
    pub(crate) exe: PathBuf,
    pub(crate) rt: Runtime,
    pub(crate) tls: Option<TlsFiles>,
}

#[derive(Clone, Copy, PartialEq)]
pub(crate) enum TlsSide {
    Off,
    Server,
    Client,
}

impl Ctx {
    pub(crate) fn prefix(&self) -> String {
        format!("iox2_sc{}_", self.pid)
    }

    /// `cmd` with the TLS variables of `side` only.
    pub(crate) fn tls_env(&self, cmd: &mut Command, side: TlsSide) -> Result<(), Error> {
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

    pub(crate) fn role(
        &self,
        role: &str,
        extra: &[String],
        side: TlsSide,
    ) -> Result<Command, Error> {
        let mut cmd = Command::new(&self.exe);
        cmd.args(["--role", role]).args(extra);
        self.tls_env(&mut cmd, side)?;
        Ok(cmd)
    }

    pub(crate) fn common(&self, run: &str) -> Vec<String> {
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
pub(crate) struct ReplayProc {
    proc: Proc,
    pub(crate) addr: String,
    client: ReplayClient,
}

impl ReplayProc {
    pub(crate) fn start(ctx: &Ctx, run: &str, tls: bool, token: &str) -> Result<ReplayProc, Error> {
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
    pub(crate) fn stop(self) -> Result<(), Error> {
        drop(self.client);
        self.proc.stop(Duration::from_secs(30))
    }

    /// Polls Stats until `done` holds for it or `timeout` passes; the last answer.
    pub(crate) fn wait_for(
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
pub(crate) struct Sample {
    pub(crate) at: Instant,
    pub(crate) accepted: u64,
    pub(crate) steps: u64,
    pub(crate) replay_cpu: f64,
    pub(crate) load_cpu: f64,
}

pub(crate) fn sample(ctx: &Ctx, replay: &ReplayProc, load: &[u32]) -> Result<Sample, Error> {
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
pub(crate) fn idle_replay_cores(ctx: &Ctx, seconds: f64) -> Result<f64, Error> {
    let replay = ReplayProc::start(ctx, &format!("scale-{}-idle", ctx.pid), false, "")?;
    // past its start-up
    std::thread::sleep(Duration::from_millis(500));
    let s0 = sample(ctx, &replay, &[])?;
    std::thread::sleep(Duration::from_secs_f64(seconds));
    let s1 = sample(ctx, &replay, &[])?;
    replay.stop()?;
    Ok((s1.replay_cpu - s0.replay_cpu) / s1.at.duration_since(s0.at).as_secs_f64())
}
