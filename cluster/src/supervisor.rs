//! `learner --actors N`: the whole local cluster from one command.
//!
//! The supervisor finds the sibling binaries (`replay`, `model-trainer` for MSCV, `actor`) next
//! to its own executable, writes each a TOML config derived from the one [`TrainConfig`]
//! (`<run>/cluster/<name>.toml`: same task, seed offsets, ports, one iceoryx2 run name unique to
//! this run), and starts them as child processes logging to `<run>/logs/<name>.log`, while this
//! process serves the policy and runs the training loop ([`crate::distributed`]).
//!
//! - **Start order**: the policy service's listener is bound first, and the listeners of replay
//!   and the model trainer too (children that dial early queue in a backlog); then replay; once
//!   replay's health service answers SERVING, the model trainer and the actors.
//! - **Ports**: the learner binds replay's and the model trainer's ports itself (port 0: the
//!   kernel's choice, with no race) and each start of the child inherits the socket
//!   (`--listen-fd 3`), so a restarted child serves on the same port and its callers reconnect
//!   to where they were.
//! - **Restarts**: a child that exits while training runs is restarted after a backoff
//!   (`cluster.restart_backoff_ms`, doubling up to 10 s) and its exit status logged. A child
//!   that ran `cluster.stable_after_secs` was stable and starts a new count; after
//!   `cluster.max_fast_crashes` consecutive crashes, each within that time of its start, the
//!   supervisor gives up: training stops (with its final checkpoint) and the run ends with an
//!   error naming the child and its log. A restarted actor gets a new seed, so that it does not
//!   replay the episodes it already delivered.
//! - **Stop**: when training ends, on Ctrl-C (the children run in their own process group, so a
//!   terminal's Ctrl-C reaches only the learner, which stops them in order) or on a give-up:
//!   actors, then the model trainer, then replay, each SIGTERM and then SIGKILL after
//!   `cluster.stop_grace_secs`. Children also get SIGTERM from the kernel when the learner
//!   dies, even by SIGKILL (`PR_SET_PDEATHSIG`), so no orphan keeps running.

use std::future::Future;
use std::net::{IpAddr, SocketAddr};
use std::path::{Path, PathBuf};
use std::process::{ExitStatus, Stdio};
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use mscv_envs::EnvId;
use tokio::process::{Child, Command};
use tokio::sync::mpsc;
use tokio_util::sync::{CancellationToken, DropGuard};
use tracing::{info, warn};

use crate::error::Error;
use crate::secrets::{self, Secrets};
use mscv_learner::config::{AlgoKind, TrainConfig};
use mscv_learner::distributed::{self, ClusterHealth, Launch};
use mscv_learner::report::RunReport;

/// Longest delay between two restarts of a child.
const MAX_RESTART_DELAY: Duration = Duration::from_secs(10);
/// How long replay may take to accept connections before the rest starts anyway.
const READY_TIMEOUT: Duration = Duration::from_secs(60);

/// Offset of the model trainer's seed from the run's (the in-process trainer uses the same).
const MODEL_TRAINER_SEED: u64 = 2;
/// Seed step between a resumed run's iterations, as in process.
const ITERATION_SEED_STEP: u64 = 1_000_003;
/// Seed step between restarts of an actor.
const RESTART_SEED_STEP: u64 = 104_729;

/// The environment variables that carry credentials, which no child inherits.
const CREDENTIAL_ENV: &[&str] = &[
    "MSCV_TOKEN",
    "MSCV_TOKEN_FILE",
    "MSCV_LEARNER_TOKEN_FILE",
    "MSCV_TRAINER_TOKEN_FILE",
    "MSCV_ACTOR_TOKENS_FILE",
    "MSCV_READ_TOKEN_FILE",
];

/// What a child is; the order of the variants is the stop order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
enum Role {
    Actor,
    ModelTrainer,
    Replay,
}

/// One supervised child process.
#[derive(Debug, Clone)]
struct ChildSpec {
    name: String,
    role: Role,
    program: PathBuf,
    config: PathBuf,
    log: PathBuf,
    /// Actors: the seed of the first start; restarts step away from it.
    seed: Option<u64>,
    /// Scheduling niceness the child starts with (0: the learner's own).
    nice: i32,
    /// The socket a serving child inherits as [`mscv_proto::server::INHERITED_LISTENER_FD`].
    listener: Option<Arc<std::net::TcpListener>>,
    /// `--metrics-listen` of the child.
    metrics: Option<SocketAddr>,
}

/// The binary `name` next to the running learner.
fn sibling(name: &'static str) -> Result<PathBuf, Error> {
    let exe = std::env::current_exe().map_err(Error::io("the learner's executable"))?;
    let dir = exe.parent().unwrap_or(Path::new("."));
    let path = dir.join(name);
    if path.is_file() {
        Ok(path)
    } else {
        Err(Error::MissingBinary { name, path })
    }
}

/// The listening socket of a child that serves on `host:port` (port 0: the kernel's choice).
/// The supervisor holds it for the whole run and hands it to every start of the child
/// (`--listen-fd`): no race between choosing a port and listening on it, the same port after a
/// restart, and callers that dial meanwhile wait in its backlog instead of being refused.
fn bind_for_child(host: IpAddr, port: u16) -> Result<Arc<std::net::TcpListener>, Error> {
    let addr = SocketAddr::new(host, port);
    std::net::TcpListener::bind(addr)
        .map(Arc::new)
        .map_err(|source| Error::from(mscv_proto::Error::Bind { addr, source }))
}

/// An iceoryx2 run name unique to this run: the run directory's name and the learner's pid.
fn derive_run_name(run_dir: &Path) -> String {
    let base: String = run_dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default()
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.') {
                c
            } else {
                '-'
            }
        })
        .take(40)
        .collect();
    let base = if base.is_empty() { "run".into() } else { base };
    format!("{base}-{}", std::process::id())
}

fn write_config<T: serde::Serialize>(path: &Path, cfg: &T) -> Result<(), Error> {
    let text = toml::to_string_pretty(cfg).map_err(|e| Error::Internal(e.to_string()))?;
    mscv_metrics::write_atomic(path, text.as_bytes())?;
    Ok(())
}

/// The cluster as configured: every child with its config file written.
struct Plan {
    children: Vec<ChildSpec>,
    replay: SocketAddr,
}

fn plan(
    cfg: &TrainConfig,
    secrets: &Secrets,
    learner_port: u16,
    resume: bool,
    iteration: u64,
) -> Result<Plan, Error> {
    let c = &cfg.cluster;
    let env: EnvId = cfg.env.parse()?;
    let run_dir = cfg.run_dir();
    let cluster_dir = run_dir.join("cluster");
    let logs = run_dir.join("logs");
    for d in [&cluster_dir, &logs] {
        std::fs::create_dir_all(d).map_err(Error::io(d))?;
    }
    let run_name = c
        .run_name
        .clone()
        .unwrap_or_else(|| derive_run_name(&run_dir));
    let learner_addr = c.local_addr(learner_port);
    let replay_listen = SocketAddr::new(c.host, c.replay_port);
    let model_listen = SocketAddr::new(c.host, c.model_port);
    let mut children = Vec::new();

    let replay_cfg = mscv_replay_service::ServiceConfig {
        listen: replay_listen,
        run: run_name.clone(),
        env,
        capacity_steps: cfg.model_trainer.replay_capacity_steps(cfg.batch_steps),
        max_staleness: cfg.model_trainer.max_staleness,
        token: None,
        access: secrets.replay_access(),
        learner_addr: learner_addr.clone(),
        rate_limiter: mscv_replay::RateLimiterConfig::MinSize {
            min_size: cfg.batch_steps.min(1000) as u64,
        },
        allow_open: c.allow_open,
        ..Default::default()
    };
    let path = cluster_dir.join("replay.toml");
    write_config(&path, &replay_cfg)?;
    children.push(ChildSpec {
        name: "replay".into(),
        role: Role::Replay,
        program: sibling("replay")?,
        config: path,
        log: logs.join("replay.log"),
        seed: None,
        nice: 0,
        listener: None,
        metrics: c.child_metrics(1),
    });

    if cfg.algo == AlgoKind::Mscv {
        let checkpoints = cluster_dir.join("model-trainer");
        if !resume && checkpoints.exists() {
            // a fresh run must not resume the previous run's model
            std::fs::remove_dir_all(&checkpoints).map_err(Error::io(&checkpoints))?;
        }
        let min_updates = cfg.min_model_updates();
        let model_cfg = mscv_model_trainer::Config {
            listen: model_listen,
            learner: learner_addr.clone(),
            replay: c.local_addr(c.replay_port),
            token: None,
            access: secrets.model_trainer_access(),
            env: cfg.env.clone(),
            seed: cfg.seed.wrapping_add(MODEL_TRAINER_SEED),
            train_value: true,
            // the in-process trainer's ratio of value to model steps per batch
            value_steps_per_model_step: cfg.model_trainer.value_steps_per_model_step(),
            min_model_updates: min_updates,
            until_converged: cfg.model_trainer.until_converged,
            batch_steps: cfg.batch_steps as u64,
            publish_every: min_updates.max(1),
            // pretraining sees the initial policy's first batch
            min_replay_steps: cfg.batch_steps as u64,
            checkpoint_dir: Some(checkpoints),
            algorithm: cfg.algorithm.clone(),
            allow_open: c.allow_open,
            ..Default::default()
        };
        let path = cluster_dir.join("model-trainer.toml");
        write_config(&path, &model_cfg)?;
        children.push(ChildSpec {
            name: "model-trainer".into(),
            role: Role::ModelTrainer,
            program: sibling("model-trainer")?,
            config: path,
            log: logs.join("model-trainer.log"),
            seed: None,
            nice: 0,
            listener: None,
            metrics: c.child_metrics(2),
        });
    }

    let actor = sibling("actor")?;
    // a resumed run's actors do not replay the episodes of the first run
    let base_seed = cfg
        .seed
        .wrapping_add(iteration.wrapping_mul(ITERATION_SEED_STEP));
    for i in 0..c.actors {
        let name = format!("actor-{i}");
        let actor_cfg = mscv_actor::ActorConfig {
            actor_id: i as u32,
            env,
            num_envs: cfg.collect.num_envs,
            threads: cfg.collect.threads,
            seed: base_seed,
            segment_len: cfg.collect.segment_len,
            learner_addr: learner_addr.clone(),
            transport: mscv_actor::Transport::Shm,
            run: run_name.clone(),
            replay_addr: c.local_addr(c.replay_port),
            token: None,
            access: secrets.actor_access(i),
            // a batch per actor and version at most: without it the actors step on with a
            // version whose batch is full for as long as the update (and the model trainer's
            // gate) takes, 10x the batch for MSCV, and take the model trainer's cores
            max_steps_per_version: cfg.batch_steps as u64,
            ..Default::default()
        };
        let path = cluster_dir.join(format!("{name}.toml"));
        write_config(&path, &actor_cfg)?;
        children.push(ChildSpec {
            name: name.clone(),
            role: Role::Actor,
            program: actor.clone(),
            config: path,
            log: logs.join(format!("{name}.log")),
            seed: Some(base_seed),
            nice: c.actor_niceness,
            listener: None,
            metrics: c.child_metrics(3u16.saturating_add(i as u16)),
        });
    }
    Ok(Plan {
        children,
        replay: SocketAddr::new(c.connect_host(), c.replay_port),
    })
}

fn describe(status: ExitStatus) -> String {
    use std::os::unix::process::ExitStatusExt;
    match (status.code(), status.signal()) {
        (Some(code), _) => format!("exit code {code}"),
        (None, Some(sig)) => format!("signal {sig}"),
        _ => status.to_string(),
    }
}

fn spawn(spec: &ChildSpec, start: u64) -> Result<Child, Error> {
    use std::io::Write;
    let open_log = || {
        std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&spec.log)
            .map_err(Error::io(&spec.log))
    };
    let mut log = open_log()?;
    let _ = writeln!(log, "--- {} start {start} ---", spec.name);
    let mut cmd = Command::new(&spec.program);
    cmd.arg("--config").arg(&spec.config);
    if let Some(seed) = spec.seed {
        let seed = seed.wrapping_add(start.wrapping_mul(RESTART_SEED_STEP));
        cmd.arg("--seed").arg(seed.to_string());
    }
    let inherit = spec.listener.as_ref().map(|l| {
        use std::os::fd::AsRawFd;
        l.as_raw_fd()
    });
    if let Some(m) = spec.metrics {
        cmd.arg("--metrics-listen").arg(m.to_string());
    }
    if inherit.is_some() {
        cmd.arg("--listen-fd")
            .arg(mscv_proto::server::INHERITED_LISTENER_FD.to_string());
    }
    // a child's credentials are the files its config names; what the learner's environment
    // holds for itself must not override them
    for var in CREDENTIAL_ENV {
        cmd.env_remove(var);
    }
    cmd.env("NO_COLOR", "1")
        .stdin(Stdio::null())
        .stdout(Stdio::from(open_log()?))
        .stderr(Stdio::from(log))
        // a terminal's Ctrl-C goes to the learner only, which stops the children in order
        .process_group(0)
        .kill_on_drop(true);
    #[cfg(target_os = "linux")]
    {
        let parent = std::process::id();
        let nice = spec.nice;
        // SAFETY: between fork and exec the closure only makes async-signal-safe calls
        // (dup2, fcntl, prctl, getppid, setpriority) and allocates nothing. The listener's
        // descriptor stays open in the learner for the whole run, so it is valid here.
        unsafe {
            cmd.pre_exec(move || {
                if let Some(fd) = inherit {
                    let to = mscv_proto::server::INHERITED_LISTENER_FD;
                    // dup2 onto itself would keep close-on-exec set: clear it instead
                    let rc = if fd == to {
                        libc::fcntl(fd, libc::F_SETFD, 0)
                    } else {
                        libc::dup2(fd, to)
                    };
                    if rc == -1 {
                        return Err(std::io::Error::last_os_error());
                    }
                }
                if nice != 0 && libc::setpriority(libc::PRIO_PROCESS, 0, nice) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
                // the child gets SIGTERM when the learner dies, even by SIGKILL
                if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
                // the learner died before the prctl took effect
                if libc::getppid() as u32 != parent {
                    return Err(std::io::Error::from_raw_os_error(libc::ESRCH));
                }
                Ok(())
            });
        }
    }
    cmd.spawn().map_err(|source| Error::Spawn {
        name: spec.name.clone(),
        source,
    })
}

/// SIGTERM, then SIGKILL after `grace`.
async fn terminate(child: &mut Child, name: &str, grace: Duration) {
    if let Some(pid) = child.id() {
        // SAFETY: kill(2) with a pid of our own unreaped child; no memory is involved.
        unsafe {
            libc::kill(pid as libc::pid_t, libc::SIGTERM);
        }
    }
    match tokio::time::timeout(grace, child.wait()).await {
        Ok(Ok(status)) => info!(child = name, status = %describe(status), "stopped"),
        Ok(Err(e)) => warn!(child = name, error = %e, "cannot wait for child"),
        Err(_) => {
            warn!(
                child = name,
                grace_s = grace.as_secs(),
                "still running after sigterm, killing"
            );
            let _ = child.kill().await;
        }
    }
}

/// How a child's supervision is tuned.
#[derive(Debug, Clone, Copy)]
struct Policy {
    first_delay: Duration,
    stable_after: Duration,
    max_fast_crashes: u32,
    grace: Duration,
}

/// Keeps one child running until `stop`; reports a give-up on `failed`. The child starts once
/// `start_after` is cancelled (a one-shot "go"). With `ready`, the child's address is polled
/// until it serves and then the guard is dropped, which cancels the token others start after;
/// the guard also drops, and so lets them start, if this child never gets that far.
async fn supervise(
    spec: ChildSpec,
    policy: Policy,
    start_after: CancellationToken,
    stop: CancellationToken,
    health: Arc<ClusterHealth>,
    failed: mpsc::UnboundedSender<Error>,
    ready: Option<(SocketAddr, DropGuard)>,
) {
    tokio::select! {
        () = start_after.cancelled() => {}
        () = stop.cancelled() => return,
    }
    let actor = spec.role == Role::Actor;
    let mut crashes = 0u32;
    let mut delay = policy.first_delay;
    let mut ready = ready;
    for start in 0u64.. {
        if stop.is_cancelled() {
            return;
        }
        let mut child = match spawn(&spec, start) {
            Ok(c) => c,
            Err(e) => {
                let _ = failed.send(e);
                return;
            }
        };
        let began = Instant::now();
        info!(child = %spec.name, pid = child.id(), start, log = %spec.log.display(), "started");
        if actor {
            health.actors_alive.fetch_add(1, Ordering::Relaxed);
        }
        if let Some((addr, go)) = ready.take() {
            let stop = stop.clone();
            tokio::spawn(async move {
                let deadline = Instant::now() + READY_TIMEOUT;
                // a connect alone proves nothing: the learner holds the socket and the kernel
                // accepts into its backlog before the child serves; the health service answers
                // only once it does
                let addr = addr.to_string();
                while Instant::now() < deadline && !stop.is_cancelled() {
                    let status = mscv_proto::server::health_status(&addr, "").await;
                    if matches!(status, Ok(mscv_proto::server::HealthStatus::Serving)) {
                        break;
                    }
                    tokio::select! {
                        () = tokio::time::sleep(Duration::from_millis(100)) => {}
                        () = stop.cancelled() => break,
                    }
                }
                drop(go);
            });
        }
        let status = tokio::select! {
            s = child.wait() => Some(s),
            () = stop.cancelled() => None,
        };
        if actor {
            health.actors_alive.fetch_sub(1, Ordering::Relaxed);
        }
        let status = match status {
            None => {
                terminate(&mut child, &spec.name, policy.grace).await;
                return;
            }
            Some(Ok(s)) => describe(s),
            Some(Err(e)) => format!("wait failed: {e}"),
        };
        if stop.is_cancelled() {
            return;
        }
        let ran = began.elapsed();
        if ran >= policy.stable_after {
            crashes = 0;
            delay = policy.first_delay;
        }
        crashes += 1;
        health.restarts.fetch_add(1, Ordering::Relaxed);
        metrics::counter!("mscv_supervisor_restarts_total", "child" => spec.name.clone())
            .increment(1);
        warn!(
            child = %spec.name,
            status = %status,
            ran_s = ran.as_secs(),
            crashes,
            restart_in_ms = delay.as_millis() as u64,
            "child exited"
        );
        if crashes >= policy.max_fast_crashes {
            let _ = failed.send(Error::GaveUp {
                name: spec.name.clone(),
                crashes,
                within_secs: policy.stable_after.as_secs(),
                last: status,
                log: spec.log.clone(),
            });
            return;
        }
        tokio::select! {
            () = tokio::time::sleep(delay) => {}
            () = stop.cancelled() => return,
        }
        delay = (delay * 2).min(MAX_RESTART_DELAY);
    }
}

/// Starts the local cluster, trains, and stops it: see the module docs.
pub async fn run(
    mut cfg: TrainConfig,
    mut launch: Launch,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<RunReport, Error> {
    cfg.validate()?;
    // every child inherits this environment, so they all serve and dial alike
    mscv_runtime::tls::check_same_on_both_ends().map_err(mscv_proto::Error::from)?;
    if cfg.cluster.actors == 0 {
        return Err(mscv_learner::config::ConfigError::Invalid {
            field: "cluster.actors".into(),
            reason: "must be at least 1 to start a cluster".into(),
        }
        .into());
    }
    let host = cfg.cluster.host;
    let listener = mscv_proto::bind(Some(host), cfg.cluster.learner_port).await?;
    let learner_port = listener
        .local_addr()
        .map_err(Error::io("policy listener"))?
        .port();
    cfg.cluster.learner_port = learner_port;
    let replay_listener = bind_for_child(host, cfg.cluster.replay_port)?;
    cfg.cluster.replay_port = replay_listener
        .local_addr()
        .map_err(Error::io("replay's listener"))?
        .port();
    let model_listener = if cfg.algo == AlgoKind::Mscv {
        let l = bind_for_child(host, cfg.cluster.model_port)?;
        cfg.cluster.model_port = l
            .local_addr()
            .map_err(Error::io("the model trainer's listener"))?
            .port();
        Some(l)
    } else {
        None
    };
    if cfg.cluster.replay_addr.is_some() || cfg.cluster.model_addr.is_some() {
        warn!("cluster.replay_addr and cluster.model_addr are ignored: --actors starts them here");
        cfg.cluster.replay_addr = None;
        cfg.cluster.model_addr = None;
    }
    let run_dir = cfg.run_dir();
    if cfg.cluster.run_name.is_none() {
        cfg.cluster.run_name = Some(derive_run_name(&run_dir));
    }
    // before anything of a previous run is touched: a fresh start over one is refused here
    mscv_learner::checkpoint::prepare_run_dir(&run_dir, launch.mode)?;
    let resume = launch.mode == mscv_learner::checkpoint::RunDirMode::Resume;
    let secrets = {
        let mut c = cfg.clone();
        let s = tokio::task::spawn_blocking(move || secrets::prepare(&mut c).map(|s| (s, c)))
            .await
            .map_err(|e| Error::Internal(e.to_string()))??;
        cfg = s.1;
        s.0
    };
    let iteration = if resume {
        mscv_learner::checkpoint::Checkpoints::new(&run_dir)
            .latest()
            .map_or(0, |(s, _)| s.iteration)
    } else {
        0
    };
    let mut plan = {
        let cfg = cfg.clone();
        let secrets = secrets.clone();
        tokio::task::spawn_blocking(move || plan(&cfg, &secrets, learner_port, resume, iteration))
            .await
            .map_err(|e| Error::Internal(e.to_string()))??
    };
    for spec in &mut plan.children {
        spec.listener = match spec.role {
            Role::Replay => Some(replay_listener.clone()),
            Role::ModelTrainer => model_listener.clone(),
            Role::Actor => None,
        };
    }
    info!(
        learner = %cfg.cluster.local_addr(learner_port),
        replay = %plan.replay,
        model_trainer = ?(cfg.algo == AlgoKind::Mscv).then(|| cfg.cluster.model_addr()),
        actors = cfg.cluster.actors,
        run = cfg.cluster.run_name.as_deref().unwrap_or_default(),
        logs = %run_dir.join("logs").display(),
        "starting local cluster"
    );

    let health = Arc::new(ClusterHealth {
        actors: cfg.cluster.actors,
        ..ClusterHealth::default()
    });
    launch.cluster = Some(health.clone());
    let policy = Policy {
        first_delay: Duration::from_millis(cfg.cluster.restart_backoff_ms),
        stable_after: Duration::from_secs(cfg.cluster.stable_after_secs),
        max_fast_crashes: cfg.cluster.max_fast_crashes,
        grace: Duration::from_secs(cfg.cluster.stop_grace_secs),
    };
    let (failed_tx, mut failed_rx) = mpsc::unbounded_channel();
    let now = CancellationToken::new();
    now.cancel();
    let replay_ready = CancellationToken::new();
    let mut stops: Vec<(Role, CancellationToken)> = Vec::new();
    let mut tasks = Vec::new();
    let mut replay_ready_guard = Some(replay_ready.clone().drop_guard());
    for spec in plan.children {
        let stop = CancellationToken::new();
        let (start_after, ready) = match spec.role {
            Role::Replay => (
                now.clone(),
                replay_ready_guard.take().map(|guard| (plan.replay, guard)),
            ),
            _ => (replay_ready.clone(), None),
        };
        stops.push((spec.role, stop.clone()));
        tasks.push((
            spec.role,
            tokio::spawn(supervise(
                spec,
                policy,
                start_after,
                stop,
                health.clone(),
                failed_tx.clone(),
                ready,
            )),
        ));
    }
    drop(failed_tx);

    // training stops on the caller's shutdown or when a child is given up on
    let train_stop = CancellationToken::new();
    let (failure_tx, failure_rx) = tokio::sync::oneshot::channel::<Error>();
    let train_stop_tx = train_stop.clone();
    let watchdog = tokio::spawn(async move {
        tokio::select! {
            () = shutdown => {}
            Some(e) = failed_rx.recv() => {
                tracing::error!(error = %e, "giving up on the cluster");
                let _ = failure_tx.send(e);
            }
        }
        train_stop_tx.cancel();
    });
    let (finished_tx, finished) = tokio::sync::oneshot::channel();
    let (release, release_rx) = tokio::sync::oneshot::channel();
    launch.linger = Some(distributed::Linger {
        finished: finished_tx,
        release: release_rx,
    });
    let mut training = tokio::spawn(distributed::run(cfg, launch, listener, async move {
        train_stop.cancelled().await;
    }));
    // the children stop while the policy service still answers them
    let early = tokio::select! {
        _ = finished => None,
        r = &mut training => Some(r),
    };

    info!("stopping the cluster");
    for role in [Role::Actor, Role::ModelTrainer, Role::Replay] {
        for (r, stop) in &stops {
            if *r == role {
                stop.cancel();
            }
        }
        for (r, task) in tasks.iter_mut() {
            if *r == role {
                let _ = task.await;
            }
        }
    }
    let _ = release.send(());
    let report = match early {
        Some(r) => r,
        None => training.await,
    }
    .map_err(|e| Error::Internal(format!("training task: {e}")))?;
    watchdog.abort();
    if let Ok(e) = failure_rx.await {
        return Err(e);
    }
    Ok(report?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn run_names_are_valid_channel_names_and_unique_per_process() {
        for dir in ["runs/Hopper-v5-mscv-s0", "/tmp/a b/ü", "", "/"] {
            let name = derive_run_name(Path::new(dir));
            mscv_replay::shm::ChannelConfig::new(name.clone())
                .validate()
                .unwrap_or_else(|e| panic!("{dir:?} gave {name:?}: {e}"));
            assert!(name.ends_with(&format!("-{}", std::process::id())));
        }
        let long = "x".repeat(200);
        assert!(derive_run_name(Path::new(&long)).len() <= 64);
    }

    #[test]
    fn exit_statuses_read_as_code_or_signal() {
        use std::os::unix::process::ExitStatusExt;
        assert_eq!(describe(ExitStatus::from_raw(3 << 8)), "exit code 3");
        assert_eq!(describe(ExitStatus::from_raw(9)), "signal 9");
    }

    // spawns /bin/false: the one unit test here that starts processes, as the restart policy
    // is private to this module
    #[tokio::test]
    async fn a_child_that_keeps_crashing_at_start_is_given_up_on() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path();
        let spec = ChildSpec {
            name: "crasher".into(),
            role: Role::Actor,
            program: "/bin/false".into(),
            config: dir.join("none.toml"),
            log: dir.join("crasher.log"),
            seed: Some(1),
            nice: 0,
            listener: None,
            metrics: None,
        };
        let policy = Policy {
            first_delay: Duration::from_millis(10),
            stable_after: Duration::from_secs(30),
            max_fast_crashes: 3,
            grace: Duration::from_secs(1),
        };
        let start_after = CancellationToken::new();
        start_after.cancel();
        let stop = CancellationToken::new();
        let health = Arc::new(ClusterHealth::default());
        let (failed, mut failures) = mpsc::unbounded_channel();
        tokio::time::timeout(
            Duration::from_secs(20),
            supervise(
                spec,
                policy,
                start_after,
                stop,
                health.clone(),
                failed,
                None,
            ),
        )
        .await
        .expect("gives up in time");
        match failures.recv().await {
            Some(Error::GaveUp { crashes, last, .. }) => {
                assert_eq!((crashes, last.as_str()), (3, "exit code 1"));
            }
            other => panic!("{other:?}"),
        }
        assert_eq!(health.restarts.load(Ordering::Relaxed), 3);
        assert_eq!(health.actors_alive.load(Ordering::Relaxed), 0);
        let log = std::fs::read_to_string(dir.join("crasher.log")).unwrap();
        assert!(log.contains("--- crasher start 2 ---"), "{log}");
    }

    #[test]
    fn stop_order_is_actors_then_model_trainer_then_replay() {
        assert!(Role::Actor < Role::ModelTrainer && Role::ModelTrainer < Role::Replay);
    }
}
