//! What a run leaves behind besides its csv and checkpoints: `summary.json` (iterations to the
//! paper's threshold, final returns, wall-clock) and `learning_curve.png`.

use std::path::{Path, PathBuf};
use std::time::Instant;

use indicatif::{ProgressBar, ProgressStyle};
use mscv_algo::IterationStats;
use mscv_metrics::plot::{Figure, Series, draw_png};
use mscv_types::Batch;
use serde::Serialize;

use crate::config::TrainConfig;

/// The return threshold of Table 1 of the paper, where the task has one.
pub fn paper_threshold(env: &str) -> Option<f64> {
    match env {
        "Swimmer-v5" => Some(90.0),
        "Reacher-v5" => Some(-7.0),
        "Walker2d-v5" => Some(2500.0),
        "Hopper-v5" => Some(2000.0),
        _ => None,
    }
}

/// What one iteration's metrics row is made of, in either wiring.
pub struct IterationRow<'a> {
    pub batch: &'a Batch,
    pub stats: &'a IterationStats,
    pub env_steps: u64,
    pub eval: Option<f64>,
    /// Every column means the same in both wirings (ARCHITECTURE.md, "Metrics"). The model
    /// trainer's means over the updates counted toward this batch (those behind the gate): the
    /// model's loss, the value function's loss (TRPO: its on-policy fit's), and the mean
    /// effective sample size of the value steps' importance weights as a fraction of their
    /// rows; NaN for TRPO where there is no model trainer.
    pub model_loss: f64,
    pub value_loss: f64,
    pub value_ess: f64,
    /// The model's age at the update: updates counted since the batch was in replay (NaN for
    /// TRPO).
    pub model_age: f64,
    /// From the start of the iteration until the batch was in hand, less `replay_s` and
    /// `model_value_s`'s part of it: collecting (in process) or waiting for the actors and
    /// replay (distributed).
    pub collect_s: f64,
    /// In process: inserting the batch into replay and assembling it back (0 distributed,
    /// where it is part of the wait for the batch).
    pub replay_s: f64,
    /// MSCV: the loop waiting for the model trainer: training model and value in process
    /// (also before the batch, with `updates_before_batch`), waiting for the gate-passing
    /// snapshot distributed; 0 for TRPO.
    pub model_value_s: f64,
    /// TRPO: the on-policy value fit after the update; 0 for MSCV.
    pub value_fit_s: f64,
    /// The deterministic evaluation (0 when none ran).
    pub eval_s: f64,
    /// From the start of the iteration to this row, checkpoints excepted (they follow it).
    pub iteration_s: f64,
    pub k_max: usize,
}

impl IterationRow<'_> {
    /// The metrics row, the same columns in both wirings and both algorithms (k_max cov/corr
    /// columns exist for MSCV; TRPO fills them with NaN), so csv files compare.
    pub fn metrics(&self) -> Vec<(String, f64)> {
        let mut row: Vec<(String, f64)> = vec![
            (
                "charts/episode_return".into(),
                self.batch.mean_episode_return().unwrap_or(f64::NAN),
            ),
            (
                "charts/episodes".into(),
                self.batch.episode_returns.len() as f64,
            ),
            ("charts/env_steps".into(), self.env_steps as f64),
            ("charts/eval_return".into(), self.eval.unwrap_or(f64::NAN)),
            ("losses/model".into(), self.model_loss),
            ("losses/value".into(), self.value_loss),
            ("losses/value_ess".into(), self.value_ess),
            ("model/updates_since_batch".into(), self.model_age),
            ("time/collect_s".into(), self.collect_s),
            ("time/replay_s".into(), self.replay_s),
            ("time/model_value_s".into(), self.model_value_s),
            ("time/update_s".into(), self.stats.timings.total),
            ("time/value_fit_s".into(), self.value_fit_s),
            ("time/eval_s".into(), self.eval_s),
            // whatever the named phases leave: snapshots, statistics, bookkeeping
            (
                "time/other_s".into(),
                (self.iteration_s
                    - self.collect_s
                    - self.replay_s
                    - self.model_value_s
                    - self.stats.timings.total
                    - self.value_fit_s
                    - self.eval_s)
                    .max(0.0),
            ),
            ("time/iteration_s".into(), self.iteration_s),
        ];
        row.extend(self.stats.metrics());
        for k in 1..=self.k_max {
            for name in [
                format!("mscv/cov_k{k}"),
                format!("mscv/corr_k{k}"),
                format!("model/state_nmse_j{k}"),
                format!("model/reward_nmse_j{k}"),
            ] {
                if !row.iter().any(|(n, _)| *n == name) {
                    row.push((name, f64::NAN));
                }
            }
        }
        row
    }

    /// The progress bar's message (or the log line without a bar).
    pub fn message(&self) -> String {
        format!(
            "return {} k={} eta={} kl={:.4}",
            self.batch
                .mean_episode_return()
                .map_or("-".into(), |r| format!("{r:.1}")),
            self.stats.k,
            self.stats.eta,
            self.stats.kl
        )
    }
}

pub fn progress_bar(len: u64, pos: u64) -> ProgressBar {
    let bar = ProgressBar::new(len).with_position(pos);
    bar.set_style(
        ProgressStyle::with_template("{elapsed_precise} [{bar:30}] iter {pos}/{len} {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    bar
}

#[derive(Debug, Clone, Serialize)]
pub struct RunReport {
    pub env: String,
    pub algo: String,
    pub seed: u64,
    pub threshold: Option<f64>,
    /// First iteration whose batch mean return reached the threshold.
    pub iterations_to_threshold: Option<u64>,
    /// First iteration whose deterministic evaluation reached it.
    pub eval_iterations_to_threshold: Option<u64>,
    /// Wall-clock seconds to the first batch at the threshold.
    pub seconds_to_threshold: Option<f64>,
    pub iterations: u64,
    pub env_steps: u64,
    pub final_return: Option<f64>,
    pub best_return: Option<f64>,
    pub final_eval_return: Option<f64>,
    pub wall_seconds: f64,
    #[serde(skip)]
    run_dir: PathBuf,
    #[serde(skip)]
    start: Option<Instant>,
    #[serde(skip)]
    curve: Vec<(f64, f64)>,
    #[serde(skip)]
    eval_curve: Vec<(f64, f64)>,
}

impl RunReport {
    pub fn new(cfg: &TrainConfig, run_dir: &Path) -> Self {
        RunReport {
            env: cfg.env.clone(),
            algo: cfg.algo.name().into(),
            seed: cfg.seed,
            threshold: cfg.target_return.or_else(|| paper_threshold(&cfg.env)),
            iterations_to_threshold: None,
            eval_iterations_to_threshold: None,
            seconds_to_threshold: None,
            iterations: 0,
            env_steps: 0,
            final_return: None,
            best_return: None,
            final_eval_return: None,
            wall_seconds: 0.0,
            run_dir: run_dir.to_path_buf(),
            start: Some(Instant::now()),
            curve: vec![],
            eval_curve: vec![],
        }
    }

    pub fn record(
        &mut self,
        iteration: u64,
        batch_return: Option<f64>,
        eval: Option<f64>,
        env_steps: u64,
    ) {
        self.iterations = iteration;
        self.env_steps = env_steps;
        let elapsed = self.start.map_or(0.0, |s| s.elapsed().as_secs_f64());
        if let Some(r) = batch_return {
            self.final_return = Some(r);
            self.best_return = Some(self.best_return.map_or(r, |b| b.max(r)));
            self.curve.push((iteration as f64, r));
            if let Some(t) = self.threshold
                && r >= t
                && self.iterations_to_threshold.is_none()
            {
                self.iterations_to_threshold = Some(iteration);
                self.seconds_to_threshold = Some(elapsed);
            }
        }
        if let Some(e) = eval {
            self.final_eval_return = Some(e);
            self.eval_curve.push((iteration as f64, e));
            if let Some(t) = self.threshold
                && e >= t
                && self.eval_iterations_to_threshold.is_none()
            {
                self.eval_iterations_to_threshold = Some(iteration);
            }
        }
    }

    /// Writes `summary.json` and `learning_curve.png` into the run directory.
    pub fn finish(&mut self, metrics: &mscv_metrics::MetricsLog) -> Result<(), crate::Error> {
        self.wall_seconds = self.start.map_or(0.0, |s| s.elapsed().as_secs_f64());
        let json = serde_json::to_vec_pretty(self)
            .map_err(|e| crate::Error::Report(format!("summary.json: {e}")))?;
        mscv_metrics::write_atomic(&self.run_dir.join("summary.json"), &json)?;
        // the whole csv, so that a resumed run's curve includes the iterations before the resume
        let (header, rows) = mscv_metrics::read_csv(&metrics.dir().join("metrics.csv"))?;
        let col = |name: &str| header.iter().position(|h| h == name);
        let series = |name: &str, label: &str| -> Option<Series> {
            let c = col(name)?;
            let points: Vec<(f64, f64)> = rows
                .iter()
                .filter(|r| r[c].is_finite())
                .map(|r| (r[0], r[c]))
                .collect();
            (!points.is_empty()).then(|| Series {
                name: label.into(),
                points,
                ..Series::default()
            })
        };
        let fig = Figure {
            title: format!("{} {} seed {}", self.env, self.algo, self.seed),
            x_label: "iteration".into(),
            y_label: "mean episode return".into(),
            threshold: self.threshold,
            series: [
                series("charts/episode_return", "batch"),
                series("charts/eval_return", "deterministic eval"),
            ]
            .into_iter()
            .flatten()
            .collect(),
        };
        if !fig.series.is_empty() {
            draw_png(&self.run_dir.join("learning_curve.png"), &fig)?;
        }
        Ok(())
    }
}
