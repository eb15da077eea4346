//! `table1`: reproduces the paper's Table 1 with the project's own runs. See `table1 --help`.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::Parser;
use mscv_harness::table1::{self, Row, RunKey, Task};
use mscv_learner::TrainConfig;

/// Runs MSCV (the default estimator and the paper's) and TRPO on Swimmer-v5, Reacher-v5,
/// Hopper-v5 and Walker2d-v5 with the paper's settings, several seeds each, and writes
/// `<out>/table1.md` (iterations to threshold on the batch mean return and on a
/// deterministic-policy evaluation, median and range over seeds, the paper's numbers beside
/// them) and a learning-curve PNG per task.
///
/// Each run is a `learner --in-process` child (with `--actors N`, a `learner --actors N` local
/// cluster) in `<out>/runs/<env>-<algo>-s<seed>/` (its log in `learner.log` there). Stop the harness at any time (Ctrl-C, or kill it); started again with
/// the same arguments it skips the finished runs and resumes the others from their last
/// checkpoint. The table is rewritten after every finished run, so a partial grid is reported
/// as far as it got.
///
/// One run per orchestrator job: `--list` prints the grid, one line per run (`index env algo
/// seed dir`; its line count is the number of jobs to ask for), and `--index I` runs only the
/// run at position I (0-based, the order `--list` prints) in the foreground, with no other
/// scheduling, then exits: 0 when that run is finished (also when it already was, which it
/// skips), non-zero when it failed or stopped before its end (started again, it resumes from
/// its checkpoint). It does not write the table: once the jobs are done, `table1
/// --report-only` with the same grid arguments and `--out` (a volume every job shares)
/// assembles it. Instead of `--index` an orchestrator can set the environment: `TABLE1_INDEX`;
/// a Kubernetes Indexed Job's own `JOB_COMPLETION_INDEX` (0-based); or a Docker Swarm
/// replicated job's `TABLE1_SWARM_SLOT="{{.Task.Slot}}"` with `TABLE1_SWARM_NODE="{{.Node.ID}}"`
/// (its slots are 0 to N-1, and the swarm renders slot 0 as the node's ID), in that order of
/// precedence; `--index-base` is subtracted from whichever is used, for an orchestrator that
/// counts from 1. `--list`, `--report-only` and `--compare` ignore them. deploy/README.md has a
/// swarm stack and a Kubernetes Job that do this.
#[derive(Debug, Parser)]
#[command(name = "table1", version)]
struct Cli {
    /// Tasks, comma-separated.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "Swimmer-v5,Reacher-v5,Hopper-v5,Walker2d-v5"
    )]
    tasks: Vec<String>,
    /// Rows, comma-separated: `mscv` (the default estimator), `mscv-paper` (the paper's exact
    /// estimator, `--preset paper`), `trpo`.
    #[arg(long, value_delimiter = ',', value_enum, default_values_t = Row::ALL)]
    algos: Vec<Row>,
    /// Seeds, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "0,1,2")]
    seeds: Vec<u64>,
    /// Where runs, the table and the curves go.
    #[arg(long, default_value = "results/table1")]
    out: PathBuf,
    /// A learner config file applied to every run before the harness's own settings (task,
    /// algorithm, seed, batch size, threshold, budget, evaluation), e.g. for ablations.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Runs at a time. Each run steps its environments on one thread; 1 suits two cores, since
    /// a run's network updates use the other.
    #[arg(long, default_value_t = 1)]
    jobs: usize,
    /// Deterministic-policy evaluation every N iterations (0: none, and no eval column).
    #[arg(long, default_value_t = 1)]
    eval_every: usize,
    /// Episodes per evaluation.
    #[arg(long, default_value_t = 3)]
    eval_episodes: usize,
    /// Override every task's iteration budget (e.g. for a quick look).
    #[arg(long)]
    budget: Option<usize>,
    /// Steps per batch instead of the paper's (5000, Walker 25000); the iteration budget grows
    /// in proportion, so that a run gets the same environment steps. For the batch-size grid
    /// of results/cv-study.
    #[arg(long)]
    batch_steps: Option<usize>,
    /// Only rewrite the table and the curves from the runs that exist.
    #[arg(long)]
    report_only: bool,
    /// Runs nothing: draws, per task, the median curves of several harness outputs in one
    /// figure, `<out>/<task>-compare.png` (`label=dir`, comma-separated; each dir is another
    /// run's `--out`, e.g. one per variant of results/cv-study).
    #[arg(long, value_delimiter = ',', value_name = "LABEL=DIR")]
    compare: Vec<String>,
    /// Runs each job as the local cluster (`learner --actors N`: replay, the model trainer and N
    /// actor processes) instead of in process, to compare the two wirings' learning. Not
    /// deterministic per seed: the model trainer's updates between batches depend on timing.
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u64).range(1..))]
    actors: Option<u64>,
    /// Runs only the run at this position of the grid (0-based unless --index-base says
    /// otherwise; `--list` prints the positions) in the foreground, and exits with its outcome.
    /// Without it, TABLE1_SWARM_SLOT or JOB_COMPLETION_INDEX is used when set (see above).
    #[arg(long, env = "TABLE1_INDEX", value_name = "I")]
    index: Option<u64>,
    /// Subtracted from the index, wherever it came from: 1 for an orchestrator that numbers its
    /// jobs from 1.
    #[arg(long, env = "TABLE1_INDEX_BASE", value_name = "B", default_value_t = 0)]
    index_base: u64,
    /// A Docker Swarm replicated job's task slot, as `{{.Task.Slot}}` renders it (0 to N-1;
    /// slot 0 comes as the node's ID, which --swarm-node identifies).
    #[arg(
        long,
        env = "TABLE1_SWARM_SLOT",
        value_name = "SLOT",
        hide_env_values = true
    )]
    swarm_slot: Option<String>,
    /// The node's ID, as `{{.Node.ID}}` renders it: a --swarm-slot equal to it is slot 0.
    #[arg(
        long,
        env = "TABLE1_SWARM_NODE",
        value_name = "ID",
        hide_env_values = true
    )]
    swarm_node: Option<String>,
    /// Prints the grid, one run per line (`index env algo seed dir`, tab-separated), and exits.
    #[arg(long)]
    list: bool,
}

fn sibling_learner() -> Result<PathBuf> {
    let exe = std::env::current_exe()?;
    let p = exe.with_file_name("learner");
    if !p.is_file() {
        bail!(
            "{} is missing: build the learner binary too (cargo build --release --bins)",
            p.display()
        );
    }
    Ok(p)
}

fn budget(cli: &Cli, task: &Task) -> usize {
    cli.budget.unwrap_or_else(|| {
        let scale = task.batch_steps as f64 / batch_steps(cli, task) as f64;
        (task.budget as f64 * scale.max(1.0)).ceil() as usize
    })
}

fn batch_steps(cli: &Cli, task: &Task) -> usize {
    cli.batch_steps.unwrap_or(task.batch_steps)
}

/// The run's own config file, from the base file and the harness's settings.
fn write_run_config(cli: &Cli, key: &RunKey, dir: &Path) -> Result<PathBuf> {
    let mut cfg = match &cli.config {
        Some(p) => TrainConfig::from_toml_file(p)?,
        None => TrainConfig::default(),
    };
    cfg.env = key.task.env.into();
    cfg.algo = key.algo.algo();
    if let Some(p) = key.algo.preset() {
        cfg.algorithm.mscv.apply_preset(p);
    }
    cfg.seed = key.seed;
    cfg.batch_steps = batch_steps(cli, &key.task);
    cfg.iterations = budget(cli, &key.task);
    cfg.target_return = Some(key.task.threshold);
    cfg.target_needs_eval = cli.eval_every > 0;
    cfg.eval_every = cli.eval_every;
    cfg.eval_episodes = cli.eval_episodes.max(1);
    cfg.run_dir = Some(dir.to_path_buf());
    cfg.collect.threads = 1;
    let path = dir.join("table1.toml");
    let text = toml::to_string_pretty(&cfg)?;
    mscv_metrics::write_atomic(&path, text.as_bytes())?;
    Ok(path)
}

fn start(cli: &Cli, learner: &Path, key: &RunKey) -> Result<Child> {
    let dir = key.dir(&cli.out);
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let config = write_run_config(cli, key, &dir)?;
    let log_path = dir.join("learner.log");
    let log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .with_context(|| format!("opening {}", log_path.display()))?;
    let mut cmd = Command::new(learner);
    match cli.actors {
        Some(n) => cmd.arg("--actors").arg(n.to_string()),
        None => cmd.arg("--in-process"),
    };
    cmd.arg("--config")
        .arg(&config)
        .arg("--resume")
        .arg("--no-progress")
        .env("NO_COLOR", "1")
        .stdin(Stdio::null())
        .stdout(Stdio::from(log.try_clone()?))
        .stderr(Stdio::from(log))
        .spawn()
        .with_context(|| format!("starting {}", learner.display()))
}

/// Done for good: its metrics say so (thresholds reached or budget spent) and the learner wrote
/// its summary.
fn finished(cli: &Cli, k: &RunKey, needs_eval: bool) -> Result<bool> {
    let o = table1::outcome(&k.dir(&cli.out).join("metrics.csv"), k.task.threshold)?;
    Ok(o.complete(k.task.budget, needs_eval) && k.dir(&cli.out).join("summary.json").exists())
}

/// The last SIGTERM or SIGINT not yet passed on to the learner child.
static STOP: AtomicBool = AtomicBool::new(false);

extern "C" fn on_stop(_: libc::c_int) {
    STOP.store(true, Ordering::SeqCst);
}

/// `--index`: one run in the foreground. A SIGTERM or SIGINT (an orchestrator stopping the job)
/// is passed on to the learner, which stops at its next iteration boundary with a checkpoint;
/// this then exits non-zero, the run unfinished.
fn run_one(cli: &Cli, key: &RunKey, index: usize, total: usize, needs_eval: bool) -> Result<()> {
    let dir = key.dir(&cli.out);
    let name = key.name();
    if finished(cli, key, needs_eval)? {
        eprintln!(
            "table1: run {index} of 0-{}, {name}: already finished in {}",
            total - 1,
            dir.display()
        );
        return Ok(());
    }
    let learner = sibling_learner()?;
    // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
    unsafe {
        let handler = on_stop as extern "C" fn(libc::c_int) as libc::sighandler_t;
        libc::signal(libc::SIGTERM, handler);
        libc::signal(libc::SIGINT, handler);
    }
    let resuming = dir.join("checkpoints").exists();
    eprintln!(
        "table1: run {index} of 0-{}, {name}, in {} ({}); its log: {}",
        total - 1,
        dir.display(),
        if resuming {
            "resuming from its checkpoint"
        } else {
            "starting"
        },
        dir.join("learner.log").display()
    );
    let mut child = start(cli, &learner, key)?;
    let status = loop {
        if let Some(status) = child.try_wait()? {
            break status;
        }
        if STOP.swap(false, Ordering::SeqCst) {
            eprintln!("table1: stopping {name} (it checkpoints at its next iteration boundary)");
            // SAFETY: kill(2) on our own child's pid
            unsafe {
                libc::kill(child.id() as libc::pid_t, libc::SIGTERM);
            }
        }
        std::thread::sleep(Duration::from_millis(200));
    };
    let o = table1::outcome(&dir.join("metrics.csv"), key.task.threshold)?;
    if status.success() && finished(cli, key, needs_eval)? {
        eprintln!(
            "table1: {name} finished: {} iterations, batch threshold {}",
            o.iterations,
            o.batch_reached.map_or("not reached".into(), |i| format!(
                "reached at iteration {i}"
            ))
        );
        return Ok(());
    }
    let log = std::fs::read_to_string(dir.join("learner.log")).unwrap_or_default();
    let lines: Vec<&str> = log.lines().collect();
    eprintln!(
        "table1: the end of {}:\n{}",
        dir.join("learner.log").display(),
        lines[lines.len().saturating_sub(30)..].join("\n")
    );
    if status.success() {
        bail!(
            "{name} stopped after {} of {} iterations, unfinished; run the same index again to \
             resume it",
            o.iterations,
            key.task.budget
        );
    }
    bail!("{name} failed ({status}) after {} iterations", o.iterations)
}

fn command_line() -> String {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.is_empty() {
        "table1".into()
    } else {
        format!("table1 {}", args.join(" "))
    }
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    let mut tasks = Vec::new();
    for name in &cli.tasks {
        match table1::task(name) {
            Some(t) => tasks.push(Task {
                budget: budget(&cli, &t),
                batch_steps: batch_steps(&cli, &t),
                ..t
            }),
            None => {
                let known: Vec<&str> = table1::TASKS.iter().map(|t| t.env).collect();
                bail!("unknown task {name:?}: Table 1 has {}", known.join(", "));
            }
        }
    }
    if cli.seeds.is_empty() || cli.algos.is_empty() || cli.jobs == 0 {
        bail!("--seeds, --algos and --jobs must be non-empty / positive");
    }
    if cli.list {
        print!(
            "{}",
            table1::list(&table1::grid(&tasks, &cli.algos, &cli.seeds), &cli.out)
        );
        return Ok(());
    }
    if let Some(p) = &cli.config {
        // refuse a bad base file before anything starts
        TrainConfig::from_toml_file(p)?;
    }
    std::fs::create_dir_all(&cli.out)?;
    if !cli.compare.is_empty() {
        let dirs: Vec<(String, PathBuf)> = cli
            .compare
            .iter()
            .map(|c| {
                c.split_once('=')
                    .map(|(l, d)| (l.to_string(), PathBuf::from(d)))
                    .with_context(|| format!("--compare {c:?}: expected LABEL=DIR"))
            })
            .collect::<Result<_>>()?;
        for png in table1::compare(&tasks, &cli.algos, &dirs, &cli.out)? {
            println!("wrote {}", png.display());
        }
        return Ok(());
    }
    let keys = table1::grid(&tasks, &cli.algos, &cli.seeds);
    let needs_eval = cli.eval_every > 0;
    let command = command_line();
    if cli.report_only {
        print!(
            "{}",
            table1::report(&cli.out, &keys, needs_eval, &command, cli.actors)?
        );
        return Ok(());
    }
    let k8s_index = std::env::var("JOB_COMPLETION_INDEX").ok();
    let index = table1::run_index(
        cli.index,
        cli.index_base,
        cli.swarm_slot.as_deref(),
        cli.swarm_node.as_deref(),
        k8s_index.as_deref(),
    )?;
    if let Some(i) = index {
        let key = table1::run_at(&keys, i)?;
        return run_one(&cli, key, i, keys.len(), needs_eval);
    }
    let learner = sibling_learner()?;

    let done = |k: &RunKey| finished(&cli, k, needs_eval);
    let mut todo = VecDeque::new();
    for k in &keys {
        if !done(k)? {
            todo.push_back(k.clone());
        }
    }
    let bar = indicatif::ProgressBar::new(keys.len() as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{elapsed_precise} [{bar:30}] {pos}/{len} runs {msg}",
        )
        .expect("valid template")
        .progress_chars("=> "),
    );
    bar.set_position((keys.len() - todo.len()) as u64);
    bar.suspend(|| {
        eprintln!(
            "table1: {} runs, {} to do, {} at a time, in {}",
            keys.len(),
            todo.len(),
            cli.jobs,
            cli.out.display()
        )
    });

    let mut running: Vec<(RunKey, Child)> = Vec::new();
    let mut failures = Vec::new();
    loop {
        while running.len() < cli.jobs {
            let Some(k) = todo.pop_front() else { break };
            let child = start(&cli, &learner, &k)?;
            running.push((k, child));
        }
        if running.is_empty() {
            break;
        }
        std::thread::sleep(Duration::from_secs(2));
        let mut i = 0;
        while i < running.len() {
            let status = running[i].1.try_wait()?;
            let Some(status) = status else {
                i += 1;
                continue;
            };
            let (k, _) = running.remove(i);
            if status.success() {
                bar.inc(1);
            } else {
                bar.suspend(|| {
                    eprintln!(
                        "table1: {} failed ({status}); its log: {}",
                        k.name(),
                        k.dir(&cli.out).join("learner.log").display()
                    )
                });
                failures.push(k.name());
            }
            table1::report(&cli.out, &keys, needs_eval, &command, cli.actors)?;
        }
        let mut msg = Vec::new();
        for (k, _) in &running {
            let o = table1::outcome(&k.dir(&cli.out).join("metrics.csv"), k.task.threshold)?;
            let last = o.curve.last().map_or("-".into(), |p| format!("{:.1}", p.1));
            msg.push(format!("{} it {} return {last}", k.name(), o.iterations));
        }
        bar.set_message(msg.join(" | "));
    }
    bar.finish_and_clear();
    let table = table1::report(&cli.out, &keys, needs_eval, &command, cli.actors)?;
    print!("{table}");
    if !failures.is_empty() {
        bail!("{} runs failed: {}", failures.len(), failures.join(", "));
    }
    Ok(())
}
