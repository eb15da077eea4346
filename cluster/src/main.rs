//! `learner`: trains a policy with MSCV or TRPO. See `learner --help`.

use std::net::{IpAddr, SocketAddr};
use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Parser;
use mscv_cluster::{local, supervisor};
use mscv_learner::checkpoint::RunDirMode;
use mscv_learner::distributed::{self, Launch};
use mscv_learner::{AlgoKind, TrainConfig};
use mscv_runtime::logging::LogArgs;

/// Trains a policy on a Gymnasium MuJoCo v5 task with MSCV (TRPO with a multi-step model-based
/// control variate) or plain TRPO.
///
/// Three wirings: `--in-process` runs every component on threads of this process
/// (deterministic); `--actors N` starts the whole local cluster (replay, the model trainer for
/// MSCV, N actors) as child processes next to this one and supervises them; with neither, this
/// process is only the learner of a distributed run, serving its policy and reaching replay and
/// the model trainer at the `[cluster]` addresses.
///
/// Settings come from the defaults in code (the paper's), then a TOML file (--config), then the
/// flags below. Every field of the file is documented in the learner crate's `config` module and
/// printed, resolved, at start. Outputs go to the run directory: metrics.csv, TensorBoard event
/// files, learning_curve.png, summary.json, config.toml and checkpoints/ (and, with --actors,
/// cluster/ with each child's config and logs/ with each child's log).
#[derive(Debug, Parser)]
#[command(name = "learner", version)]
struct Cli {
    /// TOML file with any fields of the run configuration (unknown fields are errors).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Run every component in this process (threads and channels, in-memory replay):
    /// deterministic for a given seed.
    #[arg(long, conflicts_with = "actors")]
    in_process: bool,
    /// Start the local cluster with this many actor processes (at least 1) and supervise it.
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
    actors: Option<u64>,
    /// Where the policy service listens, HOST or HOST:PORT (default 127.0.0.1:50051; port 0
    /// picks a free one). With --actors every child listens on the same host, on the
    /// `[cluster]` ports.
    #[arg(long, value_name = "HOST[:PORT]", value_parser = parse_listen)]
    listen: Option<(IpAddr, Option<u16>)>,
    /// The learner's own token inline (`ps` shows it: prefer --token-file). With --actors,
    /// absent means a fresh credential per role, kept in the run's cluster/secrets/.
    #[arg(long, env = "MSCV_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// A file holding the learner's own token (its credential on replay and the model
    /// trainer; what PublishPolicy accepts).
    #[arg(long, env = "MSCV_TOKEN_FILE", value_name = "FILE")]
    token_file: Option<PathBuf>,
    /// A file holding a read token: Act, WatchPolicy, GetPolicy and Status answer only callers
    /// with a credential the server knows (with --actors every child gets it).
    #[arg(long, env = "MSCV_READ_TOKEN_FILE", value_name = "FILE")]
    read_token_file: Option<PathBuf>,
    /// With --actors: a file of `IDS TOKEN` lines, the remote actors' tokens and the actor ids
    /// each may insert under, handed to replay beside the local actors' own.
    #[arg(long, env = "MSCV_ACTOR_TOKENS_FILE", value_name = "FILE")]
    actor_tokens_file: Option<PathBuf>,
    /// Serve those rpcs without a token on a --listen host beyond loopback
    /// (`cluster.allow_open`); without it such a setup is refused.
    #[arg(long)]
    allow_open: bool,
    /// Task, e.g. Hopper-v5, Walker2d-v5, Swimmer-v5, Reacher-v5, HalfCheetah-v5, Ant-v5.
    #[arg(long)]
    env: Option<String>,
    /// Update rule.
    #[arg(long, value_enum)]
    algo: Option<AlgoKind>,
    /// MSCV's estimator by name (`algorithm.mscv.preset`): `refined`, the default (GAE signal,
    /// Q-bar, eta*, the off-policy value refined on each batch); `paper`, the paper's exact
    /// estimator (k-step signal, Q-bar, covariance test with eta = 1, off-policy value alone);
    /// `gae`, the first implementation's (GAE with the paper's Q-bar and eta rule). Sets the
    /// signal, k_max, eta rule, control-variate form, value refinement and what Q-bar does past
    /// a real termination (`refined`: the task's smoothed termination rule; the others imagine
    /// on).
    #[arg(long, value_parser = parse_preset)]
    preset: Option<mscv_algo::config::Preset>,
    #[arg(long)]
    seed: Option<u64>,
    /// Policy updates to run.
    #[arg(long)]
    iterations: Option<usize>,
    /// Environment steps per policy update (paper: 5000; Walker2d 25000).
    #[arg(long)]
    batch_steps: Option<usize>,
    /// Stop once the batch's mean episode return reaches this.
    #[arg(long, allow_hyphen_values = true)]
    target_return: Option<f64>,
    /// Output directory (default runs/<env>-<algo>-s<seed>).
    #[arg(long)]
    run_dir: Option<PathBuf>,
    /// Environments stepped together by the actor.
    #[arg(long)]
    num_envs: Option<usize>,
    /// Threads of the actor's vectorized stepper.
    #[arg(long)]
    threads: Option<usize>,
    /// Checkpoint every N iterations (0: only at the end).
    #[arg(long)]
    checkpoint_every: Option<usize>,
    /// Evaluate the deterministic policy every N iterations (0: never).
    #[arg(long)]
    eval_every: Option<usize>,
    /// Continue from the run directory's newest usable checkpoint (LATEST is a hint: broken
    /// checkpoints are skipped with a warning). Without it, a run directory that already holds
    /// a run is refused.
    #[arg(long, conflicts_with = "restart")]
    resume: bool,
    /// Start over in a run directory that holds a run: the old one is moved aside to
    /// `<run_dir>.replaced-<unix time>` (nothing is deleted).
    #[arg(long)]
    restart: bool,
    /// No progress bar (log a line per iteration instead).
    #[arg(long)]
    no_progress: bool,
    #[command(flatten)]
    log: LogArgs,
    /// Serve Prometheus metrics on GET http://HOST:PORT/metrics (`cluster.metrics_listen`; off
    /// when not given). With --actors the children serve on the next ports (replay +1, model
    /// trainer +2, actor i +3+i), or each on a free one when PORT is 0; every process logs
    /// where. Read-only and unauthenticated: bind it where only your scraper reaches.
    #[arg(long, value_name = "HOST:PORT")]
    metrics_listen: Option<SocketAddr>,
    /// Health turns NOT_SERVING when training has finished no iteration for this many seconds
    /// (`cluster.progress_timeout_secs`, default 600; 0: never), so that a liveness probe
    /// restarts a stalled learner.
    #[arg(long, value_name = "SECS")]
    progress_timeout_secs: Option<u64>,
}

impl Cli {
    fn mode(&self) -> RunDirMode {
        match (self.resume, self.restart) {
            (true, _) => RunDirMode::Resume,
            (_, true) => RunDirMode::Restart,
            _ => RunDirMode::Fresh,
        }
    }
}

fn resolve(cli: &Cli) -> Result<TrainConfig> {
    let mut cfg = match &cli.config {
        Some(p) => TrainConfig::from_toml_file(p)?,
        None => TrainConfig::default(),
    };
    mscv_runtime::apply_flags!(cfg, cli;
        env => env,
        algo => algo,
        seed => seed,
        iterations => iterations,
        batch_steps => batch_steps,
        checkpoint_every => checkpoint_every,
        eval_every => eval_every,
        target_return => target_return,
        run_dir => run_dir,
        num_envs => collect.num_envs,
        threads => collect.threads,
        token => cluster.token,
        metrics_listen => cluster.metrics_listen,
        progress_timeout_secs => cluster.progress_timeout_secs,
    );
    if let Some(p) = cli.preset {
        cfg.algorithm.mscv.apply_preset(p);
    }
    cfg.cluster.allow_open |= cli.allow_open;
    for (flag, key) in [
        (&cli.token_file, &mut cfg.cluster.access.token_file),
        (
            &cli.read_token_file,
            &mut cfg.cluster.access.read_token_file,
        ),
        (
            &cli.actor_tokens_file,
            &mut cfg.cluster.access.actor_tokens_file,
        ),
    ] {
        if let Some(v) = flag {
            *key = Some(v.clone());
        }
    }
    if let Some(n) = cli.actors {
        cfg.cluster.actors = usize::try_from(n)?;
    }
    if let Some((host, port)) = cli.listen {
        cfg.cluster.host = host;
        if let Some(p) = port {
            cfg.cluster.learner_port = p;
        }
    }
    cfg.validate()?;
    Ok(cfg)
}

fn parse_preset(s: &str) -> Result<mscv_algo::config::Preset, String> {
    mscv_algo::config::Preset::from_name(s).ok_or_else(|| {
        format!(
            "unknown preset {s:?}; known: {}",
            mscv_algo::config::Preset::NAMES.join(", ")
        )
    })
}

/// `HOST` or `HOST:PORT` (`[::1]:50051` for IPv6 with a port).
fn parse_listen(s: &str) -> Result<(IpAddr, Option<u16>), String> {
    if let Ok(addr) = s.parse::<SocketAddr>() {
        return Ok((addr.ip(), Some(addr.port())));
    }
    s.parse::<IpAddr>()
        .map(|ip| (ip, None))
        .map_err(|_| format!("{s:?} is neither HOST nor HOST:PORT (e.g. 0.0.0.0:50051)"))
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    cli.log.init();
    mscv_runtime::exit_on_panic();
    let cfg = resolve(&cli)?;
    tracing::info!(config = %serde_json::to_string(&cfg)?, "resolved config");
    let what = format!("training {} with {}", cfg.env, cfg.algo.name());
    // one runtime for either wiring: the in-process run trains on a blocking thread of it,
    // beside the signal handler and the metrics endpoint
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    let shutdown = runtime
        .block_on(async { shutdown_signal() })
        .context("cannot install signal handlers")?;
    let mode = cli.mode();
    let progress = !cli.no_progress;
    let in_process = cli.in_process;
    let report = runtime
        .block_on(async move {
            if let Some(addr) = cfg.cluster.metrics_listen {
                mscv_runtime::telemetry::serve(addr).await?;
            }
            if in_process {
                let stop = tokio_util::sync::CancellationToken::new();
                let on_signal = stop.clone();
                tokio::spawn(async move {
                    shutdown.await;
                    on_signal.cancel();
                });
                return tokio::task::spawn_blocking(move || {
                    local::run(&cfg, mode, &stop, progress)
                })
                .await
                .map_err(|e| anyhow::anyhow!("the in-process run panicked: {e}"))?
                .map_err(anyhow::Error::from);
            }
            let launch = Launch {
                mode,
                progress,
                cluster: None,
                linger: None,
            };
            if cfg.cluster.actors > 0 {
                Ok(supervisor::run(cfg, launch, shutdown).await?)
            } else {
                let listener =
                    mscv_proto::bind(Some(cfg.cluster.host), cfg.cluster.learner_port).await?;
                Ok(distributed::run(cfg, launch, listener, shutdown).await?)
            }
        })
        .context(what)?;
    println!("{}", serde_json::to_string_pretty(&report)?);
    Ok(())
}

/// The first SIGINT or SIGTERM resolves it (the run stops at the next iteration boundary,
/// with a final checkpoint); a second one aborts.
fn shutdown_signal() -> std::io::Result<impl std::future::Future<Output = ()> + Send> {
    let first = mscv_runtime::shutdown_signal()?;
    Ok(async move {
        first.await;
        tracing::warn!("stopping after this iteration; signal again to abort");
        match mscv_runtime::shutdown_signal() {
            Ok(second) => {
                tokio::spawn(async move {
                    second.await;
                    std::process::exit(130);
                });
            }
            Err(e) => tracing::warn!(error = %e, "cannot listen for a second signal"),
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flags_replace_the_files_values_and_the_file_the_defaults() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path();
        let file = dir.join("learner.toml");
        std::fs::write(
            &file,
            "env = \"Swimmer-v5\"\nseed = 3\nbatch_steps = 2000\n[collect]\nnum_envs = 4\n\
             [algorithm.mscv]\npreset = \"gae\"\n",
        )
        .unwrap();
        let cli = Cli::try_parse_from([
            "learner",
            "--config",
            file.to_str().unwrap(),
            "--seed",
            "18446744073709551615",
            "--threads",
            "2",
            "--preset",
            "paper",
            "--token",
            "secret",
        ])
        .unwrap();
        let cfg = resolve(&cli).unwrap();
        let defaults = TrainConfig::default();
        assert_eq!(cfg.env, "Swimmer-v5");
        assert_eq!((cfg.seed, cfg.batch_steps), (u64::MAX, 2000));
        assert_eq!((cfg.collect.num_envs, cfg.collect.threads), (4, 2));
        assert_eq!(
            cfg.algorithm.mscv.preset,
            Some(mscv_algo::config::Preset::Paper)
        );
        assert_eq!(cfg.cluster.token.as_deref(), Some("secret"));
        assert_eq!(cfg.iterations, defaults.iterations);
        let bad = dir.join("absent.toml");
        let cli = Cli::try_parse_from(["learner", "--config", bad.to_str().unwrap()]).unwrap();
        let e = format!("{:#}", resolve(&cli).unwrap_err());
        assert!(e.contains("absent.toml"), "{e}");
    }
}
