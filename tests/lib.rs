//! Helpers for the workspace tests: the built binaries, run directories, a tiny config, and
//! waiting on what a run leaves on disk and in `/proc`.
//!
//! [`stack`] holds what the swarm tests share: the engine's swarm membership, the stack's
//! clean-up, its secrets.
//!
//! The tests run the binaries cargo built next to the test executable (`target/<profile>/`).
//! `cargo test --workspace` builds them; with `-p mscv-tests` alone, run `cargo build --bins`
//! of the same profile first.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

pub mod nodes;
pub mod stack;

/// The workspace's one poll-with-a-deadline (the `mscv-test-kit` crate), here for these tests.
pub use mscv_test_kit::{wait_for, wait_until};

/// `target/<profile>/`, where cargo puts the workspace's binaries.
pub fn bin_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("test executable");
    // target/<profile>/deps/cluster-<hash>
    exe.parent()
        .and_then(Path::parent)
        .expect("test executable in target/<profile>/deps")
        .to_path_buf()
}

/// A built binary, or a panic that says how to build it.
pub fn binary(name: &str) -> PathBuf {
    let p = bin_dir().join(name);
    assert!(
        p.is_file(),
        "{} is missing: build the workspace's binaries first (cargo build --bins, same profile)",
        p.display()
    );
    p
}

/// A fresh directory under the system temp dir, removed with everything in it when the guard
/// drops, also when the test fails. The learner and its children write in it, and a restarted
/// learner resumes from it: hold the guard for the whole test.
pub fn run_dir(name: &str) -> tempfile::TempDir {
    tempfile::Builder::new()
        .prefix(&format!("mscv-it-{name}-"))
        .tempdir()
        .expect("run dir")
}

/// One cluster at a time: a cluster is 4-5 processes, and several on two cores measure
/// contention (and time out) rather than the behavior under test. Hold the guard for the test.
pub fn one_cluster_at_a_time() -> std::sync::MutexGuard<'static, ()> {
    static CLUSTER: std::sync::Mutex<()> = std::sync::Mutex::new(());
    // a test that failed while holding it poisons it; the next one may still run
    CLUSTER.lock().unwrap_or_else(|e| e.into_inner())
}

/// A run small enough for two cores: Hopper, batches of 1000 steps, small model.
pub fn tiny_config(algo: &str, iterations: usize, learner_port: u16) -> String {
    format!(
        r#"env = "Hopper-v5"
algo = "{algo}"
seed = 3
iterations = {iterations}
batch_steps = 1000
checkpoint_every = 1
eval_every = 0

[collect]
num_envs = 4
threads = 1
segment_len = 100

[model_trainer]
model_updates_per_1k_steps = 20
value_updates_per_1k_steps = 100
replay_capacity_batches = 20

[algorithm.model]
hidden = [32, 32]
pretrain_steps = 20
minibatch = 64

[algorithm.value]
minibatch = 64

[cluster]
learner_port = {learner_port}
replay_port = 0
model_port = 0
stop_grace_secs = 5
restart_backoff_ms = 200
"#
    )
}

/// Starts `learner --config <dir>/config.in.toml --run-dir <dir> --no-progress ARGS`, its
/// stderr in `<dir>/learner.stderr`.
pub fn start_learner(dir: &Path, config: &str, args: &[&str]) -> Child {
    start_learner_with_env(dir, config, args, &[])
}

/// As [`start_learner`], with these environment variables set for it (and its children).
pub fn start_learner_with_env(
    dir: &Path,
    config: &str,
    args: &[&str],
    env: &[(&str, &std::ffi::OsStr)],
) -> Child {
    let cfg = dir.join("config.in.toml");
    std::fs::write(&cfg, config).expect("config");
    let stderr = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(dir.join("learner.stderr"))
        .expect("stderr file");
    Command::new(binary("learner"))
        .arg("--config")
        .arg(&cfg)
        .arg("--run-dir")
        .arg(dir)
        .arg("--no-progress")
        .args(args)
        .env("NO_COLOR", "1")
        .env_remove("MSCV_TOKEN")
        .envs(env.iter().copied())
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(stderr)
        .spawn()
        .expect("learner starts")
}

/// Waits for `child` to exit; kills it and panics after `timeout`.
pub fn wait_exit(child: &mut Child, dir: &Path, timeout: Duration) -> std::process::ExitStatus {
    let start = Instant::now();
    loop {
        if let Some(status) = child.try_wait().expect("wait") {
            return status;
        }
        if start.elapsed() > timeout {
            let _ = child.kill();
            let _ = child.wait();
            panic!(
                "learner still running after {timeout:?}; stderr:\n{}",
                tail(&dir.join("learner.stderr"))
            );
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// The last 40 lines of a file, for failure messages.
pub fn tail(path: &Path) -> String {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let lines: Vec<&str> = text.lines().collect();
    lines[lines.len().saturating_sub(40)..].join("\n")
}

/// The `step` column of `<dir>/metrics.csv`.
pub fn metric_steps(dir: &Path) -> Vec<u64> {
    let text = std::fs::read_to_string(dir.join("metrics.csv")).unwrap_or_default();
    text.lines()
        .skip(1)
        .filter_map(|l| l.split(',').next()?.parse().ok())
        .collect()
}

/// The iteration `<dir>/checkpoints/LATEST` names.
pub fn latest_checkpoint(dir: &Path) -> Option<u64> {
    let name = std::fs::read_to_string(dir.join("checkpoints/LATEST")).ok()?;
    name.trim().strip_prefix("iter-")?.parse().ok()
}

/// `(pid, command name)` of the live children of `parent`, from `/proc`.
pub fn children_of(parent: u32) -> Vec<(u32, String)> {
    let mut out = vec![];
    let Ok(rd) = std::fs::read_dir("/proc") else {
        return out;
    };
    for e in rd.flatten() {
        let Some(pid) = e.file_name().to_str().and_then(|s| s.parse::<u32>().ok()) else {
            continue;
        };
        if let Some((comm, state, ppid)) = stat(pid)
            && ppid == parent
            && state != 'Z'
        {
            out.push((pid, comm));
        }
    }
    out
}

/// Whether `pid` runs (exists and is no zombie).
pub fn alive(pid: u32) -> bool {
    stat(pid).is_some_and(|(_, state, _)| state != 'Z')
}

/// (comm, state, ppid) from `/proc/<pid>/stat`.
fn stat(pid: u32) -> Option<(String, char, u32)> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let open = s.find('(')?;
    let close = s.rfind(')')?;
    let comm = s[open + 1..close].to_string();
    let mut rest = s[close + 2..].split(' ');
    let state = rest.next()?.chars().next()?;
    let ppid = rest.next()?.parse().ok()?;
    Some((comm, state, ppid))
}

/// SIGKILL.
pub fn kill9(pid: u32) {
    // SAFETY: kill(2) on a pid; no memory is involved.
    unsafe {
        libc::kill(pid as libc::pid_t, libc::SIGKILL);
    }
}

/// `summary.json` of a finished run.
pub fn summary(dir: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(dir.join("summary.json")).expect("summary.json");
    serde_json::from_str(&text).expect("summary.json parses")
}

/// Every file under `dir`, recursively.
pub fn files_under(dir: &Path) -> Vec<PathBuf> {
    let mut out = vec![];
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).into_iter().flatten().flatten() {
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.push(p);
            }
        }
    }
    out
}

/// SIGTERM: the learner stops at the next iteration boundary, with a final checkpoint.
pub fn terminate(pid: u32) {
    // SAFETY: kill(2) on a pid; no memory is involved.
    unsafe {
        libc::kill(pid as libc::pid_t, libc::SIGTERM);
    }
}

/// The `/metrics` address a process logged in `log` ("serving Prometheus metrics"), once it has.
pub fn metrics_addr(log: &Path) -> Option<String> {
    let text = std::fs::read_to_string(log).ok()?;
    let line = text
        .lines()
        .find(|l| l.contains("serving Prometheus metrics"))?;
    let start = line.find("http://")? + "http://".len();
    let end = line[start..].find("/metrics")? + start;
    Some(line[start..end].to_string())
}

/// GET http://addr/metrics: the text exposition's samples as (name with labels, value).
pub fn scrape(addr: &str) -> Vec<(String, f64)> {
    use std::io::{Read, Write};
    let mut s = std::net::TcpStream::connect(addr).expect("metrics endpoint");
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    write!(
        s,
        "GET /metrics HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n"
    )
    .unwrap();
    let mut text = String::new();
    s.read_to_string(&mut text).expect("metrics answer");
    assert!(text.starts_with("HTTP/1.1 200"), "{text}");
    let body = &text[text.find("\r\n\r\n").map_or(0, |i| i + 4)..];
    body.lines()
        .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
        .filter_map(|l| {
            let (name, value) = l.rsplit_once(' ')?;
            Some((name.to_string(), value.parse().ok()?))
        })
        .collect()
}

/// The value of the sample named exactly `name` (labels included), if scraped.
pub fn sample(samples: &[(String, f64)], name: &str) -> Option<f64> {
    samples.iter().find(|(n, _)| n == name).map(|(_, v)| *v)
}

/// The workspace root.
pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("the tests crate sits in the workspace root")
        .to_path_buf()
}

/// Runs `cmd` to completion, panicking only if it cannot be started.
pub fn run(cmd: &mut Command) -> std::process::Output {
    cmd.output()
        .unwrap_or_else(|e| panic!("cannot run {cmd:?}: {e}"))
}

/// A finished command's stdout and stderr, for failure messages.
pub fn text(out: &std::process::Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    )
}

/// Whether a Docker engine answers; false (with a notice) means the test should return early.
/// With `MSCV_REQUIRE_DOCKER` set (CI sets it) an absent engine is a failure, not a skip.
/// `MSCV_SKIP_DOCKER=1` skips them where an engine answers (a quicker `cargo test`), unless
/// `MSCV_REQUIRE_DOCKER` is also set.
pub fn docker_engine_or_skip() -> bool {
    let required = std::env::var_os("MSCV_REQUIRE_DOCKER").is_some();
    if !required && std::env::var_os("MSCV_SKIP_DOCKER").is_some_and(|v| v != "0" && !v.is_empty())
    {
        eprintln!("skipped: MSCV_SKIP_DOCKER is set");
        return false;
    }
    let up = Command::new("docker")
        .arg("info")
        .output()
        .is_ok_and(|o| o.status.success());
    if !up {
        assert!(
            !required,
            "MSCV_REQUIRE_DOCKER is set but the Docker engine does not answer `docker info`"
        );
        eprintln!("skipped: no Docker engine answers `docker info`");
    }
    up
}

/// The project's image tagged `tag`, from the binaries this test run built.
pub fn build_image(tag: &str) {
    let built = run(Command::new(repo_root().join("deploy/build-images.sh"))
        .arg("--bin-dir")
        .arg(bin_dir())
        .arg("--tag")
        .arg(tag)
        .arg("--no-env-file"));
    assert!(
        built.status.success(),
        "build-images.sh failed: {}",
        text(&built)
    );
}

/// A single-threaded runtime for a test's gRPC calls.
pub fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap()
}

/// Where a test dials a service on this host: 127.0.0.1:port, in plaintext (a bare port
/// converts to that) or over TLS verified against a CA's certificate, the way a client outside
/// a TLS cluster dials it. Explicit rather than through `MSCV_TLS_CA`, which would change the
/// dialing of every other test in the same process.
#[derive(Debug, Clone)]
pub struct Dial {
    pub port: u16,
    /// The CA's PEM certificate and the server name its certificate carries.
    pub tls: Option<(Vec<u8>, String)>,
}

impl Dial {
    pub fn tls(port: u16, ca_pem: Vec<u8>, server_name: &str) -> Self {
        Dial {
            port,
            tls: Some((ca_pem, server_name.to_string())),
        }
    }

    /// A connected channel, or `None` while nothing answers.
    pub async fn channel(&self) -> Option<tonic::transport::Channel> {
        let Some((ca, name)) = &self.tls else {
            return mscv_proto::connect(&format!("127.0.0.1:{}", self.port))
                .await
                .ok();
        };
        let tls = tonic::transport::ClientTlsConfig::new()
            .ca_certificate(tonic::transport::Certificate::from_pem(ca))
            .domain_name(name.clone());
        tonic::transport::Channel::from_shared(format!("https://127.0.0.1:{}", self.port))
            .ok()?
            .tls_config(tls)
            .ok()?
            .connect_timeout(Duration::from_secs(5))
            .timeout(Duration::from_secs(10))
            .connect()
            .await
            .ok()
    }
}

impl From<u16> for Dial {
    fn from(port: u16) -> Self {
        Dial { port, tls: None }
    }
}

impl From<&Dial> for Dial {
    fn from(d: &Dial) -> Self {
        d.clone()
    }
}

/// A client of the learner's PolicyService on 127.0.0.1:`port`, or `None` while it does not
/// answer.
pub async fn learner_client(to: impl Into<Dial>) -> Option<mscv_proto::client::PolicyClient> {
    let ch = to.into().channel().await?;
    Some(mscv_proto::client::policy_client(
        ch,
        mscv_proto::BearerToken::default(),
    ))
}

/// The learner's Status on 127.0.0.1:`port`, or `None` while it does not answer.
pub fn learner_status(
    rt: &tokio::runtime::Runtime,
    to: impl Into<Dial>,
) -> Option<mscv_proto::v1::LearnerStatus> {
    let to = to.into();
    rt.block_on(async {
        let mut c = learner_client(to).await?;
        c.status(mscv_proto::v1::StatusRequest {})
            .await
            .ok()
            .map(|s| s.into_inner())
    })
}

/// The learner's completed iterations (its Status on 127.0.0.1:`port`), or `None` while it
/// does not answer.
pub fn learner_iteration(rt: &tokio::runtime::Runtime, to: impl Into<Dial>) -> Option<u64> {
    learner_status(rt, to).map(|s| s.iteration)
}

/// What replay did with one actor's segments (its `Stats`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ActorCount {
    pub id: u32,
    pub transport: String,
    /// Accepted.
    pub segments: u64,
    pub steps: u64,
    /// Refused: stale, anything else; and copies of segments already held.
    pub stale: u64,
    pub refused: u64,
    pub echoes: u64,
}

/// Replay's `Stats` on 127.0.0.1:`port`, or `None` while it does not answer.
pub fn replay_stats(
    rt: &tokio::runtime::Runtime,
    to: impl Into<Dial>,
) -> Option<mscv_proto::v1::ReplayStats> {
    let to = to.into();
    rt.block_on(async {
        let ch = to.channel().await?;
        let mut c = mscv_proto::client::replay_client(ch, mscv_proto::BearerToken::default());
        let s = c.stats(mscv_proto::v1::ReplayStatsRequest {}).await.ok()?;
        Some(s.into_inner())
    })
}

/// Replay's per-actor counters (`Stats` on 127.0.0.1:`port`); empty while it does not answer.
pub fn replay_actor_counts(rt: &tokio::runtime::Runtime, to: impl Into<Dial>) -> Vec<ActorCount> {
    actor_counts(replay_stats(rt, to).as_ref())
}

/// The per-actor counters of a `Stats` answer (empty for none).
pub fn actor_counts(stats: Option<&mscv_proto::v1::ReplayStats>) -> Vec<ActorCount> {
    let Some(s) = stats else {
        return Vec::new();
    };
    s.actors
        .iter()
        .map(|a| ActorCount {
            id: a.actor_id,
            transport: a.transport.clone(),
            segments: a.segments,
            steps: a.steps,
            stale: a.stale_segments,
            refused: a.refused_segments,
            echoes: a.echoed_segments,
        })
        .collect()
}

/// The segments replay counts as lost (sequence gaps), or `None` while it does not answer.
pub fn replay_lost_segments(rt: &tokio::runtime::Runtime, to: impl Into<Dial>) -> Option<u64> {
    replay_stats(rt, to).map(|s| s.lost_segments)
}

/// Segments replay accepted from actor `id` (0 before its first).
pub fn segments_of(counts: &[ActorCount], id: u32) -> u64 {
    counts.iter().find(|a| a.id == id).map_or(0, |a| a.segments)
}

/// A port nothing listens on now (a race with another process is possible but unlikely, and
/// fails the start loudly).
pub fn unused_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}
