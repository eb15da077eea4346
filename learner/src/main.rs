//! `learner`: trains a policy with MSCV or TRPO. See `learner --help`.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::{Context, Result};
use clap::Parser;
use mscv_learner::{AlgoKind, TrainConfig, local};
use tracing_subscriber::EnvFilter;

/// Trains a policy on a Gymnasium MuJoCo v5 task with MSCV (TRPO with a multi-step model-based
/// control variate) or plain TRPO.
///
/// Settings come from the defaults in code (the paper's), then a TOML file (--config), then the
/// flags below. Every field of the file is documented in the learner crate's `config` module and
/// printed, resolved, at start. Outputs go to the run directory: metrics.csv, TensorBoard event
/// files, learning_curve.png, summary.json, config.toml and checkpoints/.
#[derive(Debug, Parser)]
#[command(name = "learner", version)]
struct Cli {
    /// TOML file with any fields of the run configuration (unknown fields are errors).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Run every component in this process (threads and channels, in-memory replay):
    /// deterministic for a given seed.
    #[arg(long)]
    in_process: bool,
    /// Task, e.g. Hopper-v5, Walker2d-v5, Swimmer-v5, Reacher-v5, HalfCheetah-v5, Ant-v5.
    #[arg(long)]
    env: Option<String>,
    /// Update rule.
    #[arg(long, value_enum)]
    algo: Option<AlgoKind>,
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
    /// Continue from the run directory's latest checkpoint.
    #[arg(long)]
    resume: bool,
    /// No progress bar (log a line per iteration instead).
    #[arg(long)]
    no_progress: bool,
    /// Log format on stderr.
    #[arg(long, default_value = "text", value_parser = ["text", "json"])]
    log_format: String,
}

fn init_tracing(format: &str) {
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info"));
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    if format == "json" {
        builder.json().init();
    } else {
        builder.init();
    }
}

fn resolve(cli: &Cli) -> Result<TrainConfig> {
    let mut cfg = match &cli.config {
        Some(p) => TrainConfig::from_toml_file(p)?,
        None => TrainConfig::default(),
    };
    macro_rules! set {
        ($field:ident) => {
            if let Some(v) = cli.$field.clone() {
                cfg.$field = v;
            }
        };
    }
    set!(env);
    set!(algo);
    set!(seed);
    set!(iterations);
    set!(batch_steps);
    set!(checkpoint_every);
    set!(eval_every);
    if cli.target_return.is_some() {
        cfg.target_return = cli.target_return;
    }
    if cli.run_dir.is_some() {
        cfg.run_dir = cli.run_dir.clone();
    }
    if let Some(n) = cli.num_envs {
        cfg.collect.num_envs = n;
    }
    if let Some(t) = cli.threads {
        cfg.collect.threads = t;
    }
    cfg.validate()?;
    Ok(cfg)
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    init_tracing(&cli.log_format);
    let cfg = resolve(&cli)?;
    tracing::info!(config = %serde_json::to_string(&cfg)?, "resolved config");
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = stop.clone();
        ctrlc_handler(move || stop.store(true, Ordering::SeqCst))?;
    }
    if !cli.in_process {
        anyhow::bail!("only --in-process is available in this build; pass --in-process");
    }
    let report = local::run(&cfg, cli.resume, &stop, !cli.no_progress)
        .with_context(|| format!("training {} with {}", cfg.env, cfg.algo.name()))?;
    println!("{}", serde_json::to_string_pretty(&report)?);
    Ok(())
}

/// Ctrl-C ends the run at the next iteration boundary, with a final checkpoint; a second one
/// aborts.
fn ctrlc_handler(f: impl Fn() + Send + 'static) -> Result<()> {
    std::thread::Builder::new()
        .name("signals".into())
        .spawn(move || {
            let rt = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build();
            if let Ok(rt) = rt {
                rt.block_on(async {
                    let _ = tokio::signal::ctrl_c().await;
                    f();
                    tracing::warn!("stopping after this iteration; press ctrl-c again to abort");
                    let _ = tokio::signal::ctrl_c().await;
                    std::process::exit(130);
                });
            }
        })?;
    Ok(())
}
