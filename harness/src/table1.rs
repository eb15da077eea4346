//! The Table 1 harness: MSCV and TRPO on the paper's four tasks, several seeds each, every run a
//! `learner --in-process` child of its own (so a run can be stopped, killed and resumed from its
//! checkpoint), then the table of iterations to threshold and the learning curves.
//!
//! A run directory is `<out>/runs/<env>-<algo>-s<seed>/`. A run is complete when its
//! `summary.json` exists and says it stopped for good: the thresholds reached, or the iteration
//! budget spent. Anything else is (re)started with `--resume`. Iterations to threshold are read
//! from the whole `metrics.csv`, so a resumed run counts the iterations before its resume.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use mscv_metrics::plot::{Figure, Series, draw_png};

use mscv_learner::AlgoKind;

/// A task of Table 1 with the paper's settings and numbers.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Task {
    pub env: &'static str,
    pub threshold: f64,
    pub batch_steps: usize,
    /// Iterations a run may take before it counts as "not reached".
    pub budget: usize,
    /// The paper's Table 1 (Gym v1 tasks): iterations to threshold, MSCV and TRPO.
    pub paper_mscv: u32,
    pub paper_trpo: u32,
    /// The sb3-contrib TRPO reference on v5 from ALGORITHM.md, seeds 0, 1, 2.
    pub sb3_trpo: &'static str,
}

/// The budget is about three times the paper's TRPO count (twice for Walker, whose batches are
/// five times larger), enough to tell "slower" from "does not learn".
pub const TASKS: [Task; 4] = [
    Task {
        env: "Swimmer-v5",
        threshold: 90.0,
        batch_steps: 5000,
        budget: 100,
        paper_mscv: 21,
        paper_trpo: 30,
        sb3_trpo: "59, 61, 56",
    },
    Task {
        env: "Reacher-v5",
        threshold: -7.0,
        batch_steps: 5000,
        budget: 150,
        paper_mscv: 34,
        paper_trpo: 42,
        sb3_trpo: "83, 88, 77",
    },
    Task {
        env: "Hopper-v5",
        threshold: 2000.0,
        batch_steps: 5000,
        budget: 150,
        paper_mscv: 35,
        paper_trpo: 57,
        sb3_trpo: "37, 51, 51",
    },
    Task {
        env: "Walker2d-v5",
        threshold: 2500.0,
        batch_steps: 25000,
        budget: 500,
        paper_mscv: 167,
        paper_trpo: 279,
        sb3_trpo: "80, not reached by 120 (best 2311)",
    },
];

pub fn task(env: &str) -> Option<Task> {
    TASKS.iter().copied().find(|t| t.env == env)
}

/// A row of the table: an algorithm, and for MSCV which estimator.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Row {
    /// MSCV with the default estimator (and whatever `--config` says).
    Mscv,
    /// MSCV with the paper's exact estimator (`--preset paper`, applied after `--config`).
    MscvPaper,
    Trpo,
}

impl Row {
    pub const ALL: [Row; 3] = [Row::Mscv, Row::MscvPaper, Row::Trpo];

    pub fn name(self) -> &'static str {
        match self {
            Row::Mscv => "mscv",
            Row::MscvPaper => "mscv-paper",
            Row::Trpo => "trpo",
        }
    }

    pub fn algo(self) -> AlgoKind {
        match self {
            Row::Mscv | Row::MscvPaper => AlgoKind::Mscv,
            Row::Trpo => AlgoKind::Trpo,
        }
    }

    pub fn preset(self) -> Option<mscv_algo::config::Preset> {
        match self {
            Row::MscvPaper => Some(mscv_algo::config::Preset::Paper),
            _ => None,
        }
    }
}

/// One run of the grid.
#[derive(Debug, Clone, PartialEq)]
pub struct RunKey {
    pub task: Task,
    pub algo: Row,
    pub seed: u64,
}

impl RunKey {
    pub fn name(&self) -> String {
        format!("{}-{}-s{}", self.task.env, self.algo.name(), self.seed)
    }

    pub fn dir(&self, out: &Path) -> PathBuf {
        out.join("runs").join(self.name())
    }
}

/// The grid in the order it runs: seed by seed, so that a stopped harness leaves every task and
/// algorithm with about as many seeds done.
pub fn grid(tasks: &[Task], algos: &[Row], seeds: &[u64]) -> Vec<RunKey> {
    let mut keys = Vec::new();
    for &seed in seeds {
        for &task in tasks {
            for &algo in algos {
                keys.push(RunKey { task, algo, seed });
            }
        }
    }
    keys
}

/// Which run of the grid a single-run invocation (`table1 --index`) is, from whichever source
/// the orchestrator set, in this order:
///
/// - `index`: `--index` or `TABLE1_INDEX`;
/// - `swarm_slot`: `TABLE1_SWARM_SLOT`, the task slot of a Docker Swarm replicated job as the
///   `{{.Task.Slot}}` template renders it. A replicated job's slots are 0 to N-1, but the template
///   renders slot 0 as the node's ID (swarmkit falls back to the node ID for a task whose slot is
///   0), so a slot equal to `swarm_node` (`TABLE1_SWARM_NODE`, from `{{.Node.ID}}`) is slot 0;
/// - `k8s`: `JOB_COMPLETION_INDEX`, which a Kubernetes Indexed Job sets (0-based).
///
/// `base` (`--index-base`, `TABLE1_INDEX_BASE`) is subtracted from any of them, for an
/// orchestrator that counts from 1. `None`: no source is set, the whole grid runs.
pub fn run_index(
    index: Option<u64>,
    base: u64,
    swarm_slot: Option<&str>,
    swarm_node: Option<&str>,
    k8s: Option<&str>,
) -> Result<Option<usize>> {
    let (value, from) = if let Some(i) = index {
        (i, "--index (TABLE1_INDEX)".to_string())
    } else if let Some(slot) = swarm_slot {
        let slot = slot.trim();
        let value = match slot.parse::<u64>() {
            Ok(v) => v,
            Err(_) if swarm_node.is_some_and(|n| n.trim() == slot) => 0,
            Err(_) => anyhow::bail!(
                "TABLE1_SWARM_SLOT={slot:?} is not a task slot: expected a number, or this \
                 node's ID (TABLE1_SWARM_NODE={:?}; the swarm renders slot 0 of a replicated job \
                 as the node's ID). Set TABLE1_SWARM_SLOT to \"{{{{.Task.Slot}}}}\" and \
                 TABLE1_SWARM_NODE to \"{{{{.Node.ID}}}}\" in the service's environment",
                swarm_node.unwrap_or("")
            ),
        };
        (value, format!("TABLE1_SWARM_SLOT={slot:?}"))
    } else if let Some(v) = k8s {
        let v = v.trim();
        let value = v.parse::<u64>().with_context(|| {
            format!("JOB_COMPLETION_INDEX={v:?} is not a number (a Kubernetes Indexed Job sets it)")
        })?;
        (value, format!("JOB_COMPLETION_INDEX={v}"))
    } else {
        return Ok(None);
    };
    let index = value.checked_sub(base).with_context(|| {
        format!("{from} is {value}, below --index-base (TABLE1_INDEX_BASE) {base}")
    })?;
    Ok(Some(usize::try_from(index)?))
}

/// The run at `index` of `keys`, or an error that says how many there are.
pub fn run_at(keys: &[RunKey], index: usize) -> Result<&RunKey> {
    keys.get(index).with_context(|| {
        format!(
            "run index {index} is out of range: this grid has {} runs, indices 0 to {} \
             (`table1 --list` with the same --tasks, --algos and --seeds prints them)",
            keys.len(),
            keys.len().saturating_sub(1)
        )
    })
}

/// `table1 --list`: one line per run, `index<TAB>env<TAB>algo<TAB>seed<TAB>dir`, so that the
/// number of lines is the grid's size.
pub fn list(keys: &[RunKey], out: &Path) -> String {
    let mut s = String::new();
    for (i, k) in keys.iter().enumerate() {
        let _ = writeln!(
            s,
            "{i}\t{}\t{}\t{}\t{}",
            k.task.env,
            k.algo.name(),
            k.seed,
            k.dir(out).display()
        );
    }
    s
}

/// What a run's `metrics.csv` shows.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Outcome {
    /// Iterations completed.
    pub iterations: u64,
    /// First iteration whose batch mean return reached the threshold.
    pub batch_reached: Option<u64>,
    /// First iteration whose deterministic evaluation reached it.
    pub eval_reached: Option<u64>,
    pub best_return: Option<f64>,
    pub best_eval: Option<f64>,
    /// (iteration, batch mean return), for the curves.
    pub curve: Vec<(f64, f64)>,
    /// Wall-clock seconds to the first batch at the threshold (the sum of iteration times).
    pub seconds_to_batch: Option<f64>,
    /// The run's medians of the MSCV diagnostics: chosen k, corr(A^, A-bar), variance ratio.
    pub median_k: Option<f64>,
    pub median_corr: Option<f64>,
    pub median_var_ratio: Option<f64>,
    /// Median normalized state error of the embedding after 1 and after 2 imagined steps
    /// (`model/state_nmse_j1`, `_j2`), where the run logged them.
    pub median_model_error: [Option<f64>; 2],
}

fn median(mut v: Vec<f64>) -> Option<f64> {
    v.retain(|x| x.is_finite());
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    Some(if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    })
}

/// Reads a run's metrics (a missing file is a run not started: the default outcome).
pub fn outcome(csv: &Path, threshold: f64) -> Result<Outcome> {
    if !csv.exists() {
        return Ok(Outcome::default());
    }
    let (header, rows) =
        mscv_metrics::read_csv(csv).with_context(|| format!("reading {}", csv.display()))?;
    let col = |name: &str| header.iter().position(|h| h == name);
    let get = |row: &[f64], c: Option<usize>| c.map(|c| row[c]).filter(|v| v.is_finite());
    let (step, ret, eval, secs) = (
        col("step"),
        col("charts/episode_return"),
        col("charts/eval_return"),
        col("time/iteration_s"),
    );
    let (k, var) = (col("mscv/k"), col("mscv/var_ratio"));
    let mut o = Outcome::default();
    let mut elapsed = 0.0;
    let (mut ks, mut corrs, mut vars) = (vec![], vec![], vec![]);
    let err_cols = [col("model/state_nmse_j1"), col("model/state_nmse_j2")];
    let mut errs = [vec![], vec![]];
    for row in &rows {
        let Some(it) = get(row, step) else { continue };
        let it = it as u64;
        o.iterations = o.iterations.max(it);
        elapsed += get(row, secs).unwrap_or(0.0);
        if let Some(r) = get(row, ret) {
            o.curve.push((it as f64, r));
            o.best_return = Some(o.best_return.map_or(r, |b: f64| b.max(r)));
            if r >= threshold && o.batch_reached.is_none() {
                o.batch_reached = Some(it);
                o.seconds_to_batch = Some(elapsed);
            }
        }
        if let Some(e) = get(row, eval) {
            o.best_eval = Some(o.best_eval.map_or(e, |b: f64| b.max(e)));
            if e >= threshold && o.eval_reached.is_none() {
                o.eval_reached = Some(it);
            }
        }
        if let Some(k) = get(row, k) {
            ks.push(k);
            // the correlation of the horizon the covariance test chose
            if let Some(c) = get(row, col(&format!("mscv/corr_k{}", k as u64))) {
                corrs.push(c);
            }
        }
        if let Some(v) = get(row, var) {
            vars.push(v);
        }
        for (e, c) in errs.iter_mut().zip(err_cols) {
            e.extend(get(row, c));
        }
    }
    o.median_k = median(ks);
    o.median_corr = median(corrs);
    o.median_var_ratio = median(vars);
    o.median_model_error = errs.map(median);
    Ok(o)
}

impl Outcome {
    /// Done for good: both thresholds reached (the eval one only when evaluations run), or the
    /// budget spent.
    pub fn complete(&self, budget: usize, needs_eval: bool) -> bool {
        self.iterations >= budget as u64
            || (self.batch_reached.is_some() && (!needs_eval || self.eval_reached.is_some()))
    }
}

/// "median [min-max]" of the runs that reached, with how many did; or "not reached".
fn cell(reached: &[Option<u64>], best: &[Option<f64>], budget: usize) -> String {
    let hit: Vec<f64> = reached.iter().flatten().map(|&i| i as f64).collect();
    let n = reached.len();
    let misses = n - hit.len();
    let best_missed = reached
        .iter()
        .zip(best)
        .filter(|(r, _)| r.is_none())
        .filter_map(|(_, b)| *b)
        .fold(f64::NEG_INFINITY, f64::max);
    let miss_note = if misses > 0 {
        format!(
            "; {misses} not in {budget} (best {})",
            if best_missed.is_finite() {
                format!("{best_missed:.0}")
            } else {
                "-".into()
            }
        )
    } else {
        String::new()
    };
    match median(hit.clone()) {
        Some(m) => {
            let lo = hit.iter().copied().fold(f64::INFINITY, f64::min);
            let hi = hit.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            format!("{m:.0} [{lo:.0}-{hi:.0}] ({}/{n}{miss_note})", hit.len())
        }
        None if n == 0 => "-".into(),
        None => format!("not reached in {budget} (0/{n}; best {best_missed:.0})"),
    }
}

fn fmt_opt(v: Option<f64>, digits: usize) -> String {
    v.map_or("-".into(), |v| format!("{v:.digits$}"))
}

/// Writes `<out>/table1.md` and `<out>/<env>.png` from whatever runs exist; returns the table.
/// `actors`: the runs were `learner --actors N` local clusters, not in-process runs.
pub fn report(
    out: &Path,
    keys: &[RunKey],
    needs_eval: bool,
    command: &str,
    actors: Option<u64>,
) -> Result<String> {
    let wiring = match actors {
        Some(n) => format!(
            "a `learner --actors {n}` local cluster (replay, the model trainer and {n} actor \
             processes; not deterministic per seed)"
        ),
        None => "`learner --in-process`".to_string(),
    };
    let mut md = String::new();
    writeln!(
        md,
        "# Table 1: iterations to threshold, MSCV against TRPO\n"
    )?;
    writeln!(
        md,
        "Made by `{command}`. Each run is {wiring} with the paper's settings \
         (ALGORITHM.md: batch 5000, Walker 25000; gamma 0.995; GAE lambda 0.97; k_max 2; \
         alpha 10; [64, 64]). \"Batch\" = first iteration whose batch's finished episodes have a \
         mean return at or above the threshold; \"eval\" = first iteration whose \
         deterministic-policy evaluation reaches it; env steps = that batch iteration times \
         the batch size. Cells: median [range] over the seeds that \
         reached (reached/seeds), and the best return of those that did not.\n"
    )?;
    writeln!(
        md,
        "| task | threshold | algo | seeds | batch | eval | env steps to batch threshold | paper (v1) | sb3 TRPO (v5) | median s to batch threshold |"
    )?;
    writeln!(md, "|---|---|---|---|---|---|---|---|---|---|")?;
    let mut diag = String::new();
    writeln!(
        diag,
        "\n## Diagnostics per run\n\nMedians over a run's iterations of the chosen k, \
         corr(A^, A-bar) at that k, Var(A^ - eta A-bar)/Var(A^) (MSCV only; below 1 \
         means the control variate reduced variance), and the model's error along the \
         batch's real trajectories after 1 and 2 imagined steps (mean squared state error in \
         the model's normalized units; 1 = as large as the spread of the states).\n"
    )?;
    writeln!(
        diag,
        "| run | iterations | batch | eval | best return | median k | median corr | median var ratio | model error j=1 / j=2 |"
    )?;
    writeln!(diag, "|---|---|---|---|---|---|---|---|---|")?;

    let mut tasks: Vec<Task> = Vec::new();
    for k in keys {
        if !tasks.contains(&k.task) {
            tasks.push(k.task);
        }
    }
    for task in &tasks {
        let mut fig = curves_figure(task);
        for algo in Row::ALL {
            let runs: Vec<&RunKey> = keys
                .iter()
                .filter(|k| k.task == *task && k.algo == algo)
                .collect();
            if runs.is_empty() {
                continue;
            }
            let mut outcomes = Vec::new();
            for k in &runs {
                let o = outcome(&k.dir(out).join("metrics.csv"), task.threshold)?;
                if o.iterations > 0 {
                    outcomes.push((*k, o));
                }
            }
            let batch: Vec<Option<u64>> = outcomes
                .iter()
                .filter(|(_, o)| o.complete(task.budget, needs_eval) || o.batch_reached.is_some())
                .map(|(_, o)| o.batch_reached)
                .collect();
            let batch_best: Vec<Option<f64>> = outcomes
                .iter()
                .filter(|(_, o)| o.complete(task.budget, needs_eval) || o.batch_reached.is_some())
                .map(|(_, o)| o.best_return)
                .collect();
            let evals: Vec<Option<u64>> = outcomes
                .iter()
                .filter(|(_, o)| o.complete(task.budget, needs_eval))
                .map(|(_, o)| o.eval_reached)
                .collect();
            let eval_best: Vec<Option<f64>> = outcomes
                .iter()
                .filter(|(_, o)| o.complete(task.budget, needs_eval))
                .map(|(_, o)| o.best_eval)
                .collect();
            let secs = median(
                outcomes
                    .iter()
                    .filter_map(|(_, o)| o.seconds_to_batch)
                    .collect(),
            );
            let running = outcomes
                .iter()
                .filter(|(_, o)| !o.complete(task.budget, needs_eval))
                .count();
            let paper = match algo.algo() {
                AlgoKind::Mscv => task.paper_mscv,
                AlgoKind::Trpo => task.paper_trpo,
            };
            let sb3 = if algo == Row::Trpo {
                task.sb3_trpo
            } else {
                "-"
            };
            let seeds: Vec<String> = outcomes.iter().map(|(k, _)| k.seed.to_string()).collect();
            let steps = median(
                batch
                    .iter()
                    .flatten()
                    .map(|&i| (i as usize * task.batch_steps) as f64)
                    .collect(),
            );
            writeln!(
                md,
                "| {} | {} | {} | {}{} | {} | {} | {} | {paper} | {sb3} | {} |",
                task.env,
                task.threshold,
                algo.name(),
                if seeds.is_empty() {
                    "none yet".to_string()
                } else {
                    seeds.join(", ")
                },
                if running > 0 {
                    format!(" ({running} unfinished)")
                } else {
                    String::new()
                },
                cell(&batch, &batch_best, task.budget),
                if needs_eval {
                    cell(&evals, &eval_best, task.budget)
                } else {
                    "off".into()
                },
                steps.map_or("-".into(), |s| format!("{:.0}k", s / 1000.0)),
                fmt_opt(secs, 0),
            )?;
            for (k, o) in &outcomes {
                // TRPO has no control variate: its k and variance ratio columns are constants
                let mscv = |v: Option<f64>, d: usize| {
                    if k.algo.algo() == AlgoKind::Mscv {
                        fmt_opt(v, d)
                    } else {
                        "-".into()
                    }
                };
                writeln!(
                    diag,
                    "| {} | {} | {} | {} | {} | {} | {} | {} | {} |",
                    k.name(),
                    o.iterations,
                    o.batch_reached.map_or("-".into(), |i| i.to_string()),
                    o.eval_reached.map_or("-".into(), |i| i.to_string()),
                    fmt_opt(o.best_return, 1),
                    mscv(o.median_k, 1),
                    mscv(o.median_corr, 2),
                    mscv(o.median_var_ratio, 2),
                    match o.median_model_error {
                        [None, None] => "-".into(),
                        [a, b] => format!("{} / {}", fmt_opt(a, 3), fmt_opt(b, 3)),
                    },
                )?;
            }
            if let Some(s) = spread(outcomes.iter().map(|(_, o)| &o.curve)) {
                fig.series.push(Series {
                    name: format!("{} ({} seeds)", algo.name(), outcomes.len()),
                    ..s
                });
            }
        }
        if !fig.series.is_empty() {
            let png = out.join(format!("{}.png", task.env));
            draw_png(&png, &fig).with_context(|| format!("drawing {}", png.display()))?;
        }
    }
    md.push_str(&diag);
    writeln!(md, "\nLearning curves: `<task>.png` beside this file.")?;
    mscv_metrics::write_atomic(&out.join("table1.md"), md.as_bytes())?;
    Ok(md)
}

/// The empty learning-curve figure of a task, for [`report`] and [`compare`].
fn curves_figure(task: &Task) -> Figure {
    Figure {
        title: format!(
            "{}: batch mean return, median and range over seeds (thin: each seed)",
            task.env
        ),
        x_label: "iteration".into(),
        y_label: "mean episode return".into(),
        threshold: Some(task.threshold),
        ..Default::default()
    }
}

/// One figure per task with the median curve (and band, and each seed) of every row of
/// `algos` in every labelled harness output in `dirs` that has runs of it; returns the PNGs
/// written.
pub fn compare(
    tasks: &[Task],
    algos: &[Row],
    dirs: &[(String, PathBuf)],
    out: &Path,
) -> Result<Vec<PathBuf>> {
    let mut written = Vec::new();
    for task in tasks {
        let mut fig = curves_figure(task);
        for (label, dir) in dirs {
            let runs = dir.join("runs");
            let Ok(entries) = std::fs::read_dir(&runs) else {
                continue;
            };
            let mut names: Vec<String> = entries
                .filter_map(|e| e.ok())
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .collect();
            names.sort();
            for row in algos {
                // `<env>-<row>-s<seed>`: the `-s` keeps mscv from taking mscv-paper's runs
                let prefix = format!("{}-{}-s", task.env, row.name());
                let mut curves = Vec::new();
                for name in names.iter().filter(|n| {
                    n.strip_prefix(&prefix)
                        .is_some_and(|seed| seed.parse::<u64>().is_ok())
                }) {
                    let csv = runs.join(name).join("metrics.csv");
                    if csv.exists() {
                        let o = outcome(&csv, task.threshold)?;
                        if o.iterations > 0 {
                            curves.push(o.curve);
                        }
                    }
                }
                if let Some(s) = spread(curves.iter()) {
                    let name = if algos.len() > 1 {
                        format!("{label} {} ({} seeds)", row.name(), curves.len())
                    } else {
                        format!("{label} ({} seeds)", curves.len())
                    };
                    fig.series.push(Series { name, ..s });
                }
            }
        }
        if !fig.series.is_empty() {
            let png = out.join(format!("{}-compare.png", task.env));
            draw_png(&png, &fig).with_context(|| format!("drawing {}", png.display()))?;
            written.push(png);
        }
    }
    Ok(written)
}

/// The median curve over runs, with the min-max band, at the iterations every run has reached.
fn spread<'a>(curves: impl Iterator<Item = &'a Vec<(f64, f64)>>) -> Option<Series> {
    let curves: Vec<&Vec<(f64, f64)>> = curves.filter(|c| !c.is_empty()).collect();
    if curves.is_empty() {
        return None;
    }
    let last = curves
        .iter()
        .map(|c| c.last().map_or(0.0, |p| p.0))
        .fold(f64::INFINITY, f64::min);
    let mut points = Vec::new();
    let mut band = Vec::new();
    for &(x, _) in curves[0].iter().take_while(|p| p.0 <= last) {
        let ys: Vec<f64> = curves
            .iter()
            .filter_map(|c| c.iter().find(|p| p.0 == x).map(|p| p.1))
            .collect();
        if ys.len() != curves.len() {
            continue;
        }
        let lo = ys.iter().copied().fold(f64::INFINITY, f64::min);
        let hi = ys.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        points.push((x, median(ys).unwrap_or(f64::NAN)));
        band.push((x, lo, hi));
    }
    Some(Series {
        name: String::new(),
        points,
        band,
        // each seed to its own end: the band stops where the first seed stopped
        runs: curves.iter().map(|c| c.to_vec()).collect(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write_csv(dir: &Path, rows: &[(u64, f64, f64)]) -> PathBuf {
        std::fs::create_dir_all(dir).unwrap();
        let p = dir.join("metrics.csv");
        let mut s = String::from(
            "step,charts/episode_return,charts/eval_return,time/iteration_s,mscv/k,mscv/corr_k1,mscv/corr_k2,mscv/var_ratio,model/state_nmse_j1,model/state_nmse_j2\n",
        );
        for (i, r, e) in rows {
            let e = if e.is_nan() {
                String::new()
            } else {
                e.to_string()
            };
            s.push_str(&format!(
                "{i},{r},{e},2.0,2,0.1,0.5,0.8,{},0.2\n",
                0.01 * *i as f64
            ));
        }
        std::fs::write(&p, s).unwrap();
        p
    }

    #[test]
    fn first_iterations_at_the_threshold_are_found_in_the_csv() {
        let dir = tempfile::tempdir().unwrap();
        let p = write_csv(
            dir.path(),
            &[
                (1, 10.0, f64::NAN),
                (2, 95.0, 50.0),
                (3, 80.0, 91.0),
                (4, 99.0, 99.0),
            ],
        );
        let o = outcome(&p, 90.0).unwrap();
        assert_eq!(o.iterations, 4);
        assert_eq!(o.batch_reached, Some(2));
        assert_eq!(o.eval_reached, Some(3));
        assert_eq!(o.seconds_to_batch, Some(4.0));
        assert_eq!(o.best_return, Some(99.0));
        assert_eq!(o.median_k, Some(2.0));
        assert_eq!(o.median_corr, Some(0.5));
        let [e1, e2] = o.median_model_error.map(Option::unwrap);
        assert!((e1 - 0.025).abs() < 1e-12 && e2 == 0.2, "{e1} {e2}");
        assert!(o.complete(100, true));
        let not_yet = outcome(&p, 100.0).unwrap();
        assert_eq!(not_yet.batch_reached, None);
        assert!(!not_yet.complete(100, true));
        assert!(not_yet.complete(4, true));
    }

    #[test]
    fn cells_give_median_range_and_misses() {
        assert_eq!(
            cell(&[Some(30), Some(50), Some(40)], &[None, None, None], 100),
            "40 [30-50] (3/3)"
        );
        assert_eq!(
            cell(&[Some(30), None], &[Some(2100.0), Some(1500.0)], 100),
            "30 [30-30] (1/2; 1 not in 100 (best 1500))"
        );
        assert_eq!(
            cell(&[None], &[Some(12.0)], 100),
            "not reached in 100 (0/1; best 12)"
        );
    }

    #[test]
    fn the_run_index_comes_from_the_flag_the_swarm_slot_or_the_job_index() {
        // nothing set: the whole grid
        assert_eq!(run_index(None, 0, None, None, None).unwrap(), None);
        assert_eq!(
            run_index(Some(3), 0, None, None, Some("5")).unwrap(),
            Some(3)
        );
        assert_eq!(run_index(Some(3), 1, None, None, None).unwrap(), Some(2));
        assert!(run_index(Some(0), 1, None, None, None).is_err());
        // a replicated job's slots: numbers for 1.., the node's ID for slot 0
        let node = "idse9j8rjqzz15mt8tg7xbxlh";
        assert_eq!(
            run_index(None, 0, Some("4"), Some(node), None).unwrap(),
            Some(4)
        );
        assert_eq!(
            run_index(None, 0, Some(node), Some(node), None).unwrap(),
            Some(0)
        );
        let e = run_index(None, 0, Some("{{.Task.Slot}}"), Some(node), None).unwrap_err();
        assert!(e.to_string().contains("TABLE1_SWARM_SLOT"), "{e}");
        assert!(run_index(None, 0, Some(node), None, None).is_err());
        // the swarm slot before the Kubernetes index
        assert_eq!(
            run_index(None, 0, Some("1"), None, Some("7")).unwrap(),
            Some(1)
        );
        assert_eq!(run_index(None, 0, None, None, Some("7")).unwrap(), Some(7));
        assert!(run_index(None, 0, None, None, Some("seven")).is_err());
    }

    #[test]
    fn the_list_numbers_the_grid_and_an_index_past_it_is_refused() {
        let g = grid(&TASKS[..1], &[Row::Mscv, Row::Trpo], &[0, 1]);
        let l = list(&g, Path::new("out"));
        let lines: Vec<&str> = l.lines().collect();
        assert_eq!(lines.len(), 4);
        assert_eq!(
            lines[1],
            "1\tSwimmer-v5\ttrpo\t0\tout/runs/Swimmer-v5-trpo-s0"
        );
        assert_eq!(run_at(&g, 3).unwrap().name(), "Swimmer-v5-trpo-s1");
        let e = run_at(&g, 4).unwrap_err().to_string();
        assert!(e.contains("out of range") && e.contains("4 runs"), "{e}");
    }

    #[test]
    fn the_grid_goes_seed_by_seed() {
        let g = grid(&TASKS[..2], &[Row::Mscv, Row::Trpo], &[0, 1]);
        assert_eq!(g.len(), 8);
        assert_eq!(g[0].name(), "Swimmer-v5-mscv-s0");
        assert_eq!(g[3].name(), "Reacher-v5-trpo-s0");
        assert_eq!(g[4].seed, 1);
    }
}
