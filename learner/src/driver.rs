//! Algorithm 1's outer loop, written once for both wirings. A [`Wiring`] says where the batch
//! of policy v and the model trainer's networks for it come from and where policy v + 1 goes;
//! [`drive`] runs the iterations over it and [`RunCore`] does each iteration's work (update,
//! evaluation, metrics, checkpoints). `mscv_cluster::local` wires threads and an in-memory
//! replay, [`crate::distributed`] the replay and model-trainer processes over gRPC.
//!
//! One iteration v:
//! 1. [`Wiring::batch`]: the on-policy batch of `batch_steps` steps of policy v;
//! 2. MSCV only, [`Wiring::model`]: the model trainer's networks once they pass the update
//!    gate for batch v (at least `min_model_updates()` updates counted since the batch was in
//!    replay, each on data sampled after it was; with `model_trainer.until_converged`, fewer
//!    model steps once the model stopped improving on held-out windows of the batch, past a
//!    floor, the value steps all done). Both wirings *wait* for the gate; neither uses a
//!    snapshot that has not passed it. TRPO fits its value function on the batch,
//!    on-policy, after the update;
//! 3. the update ([`RunCore::update`]);
//! 4. [`Wiring::publish`]: policy v + 1 leaves the learner;
//! 5. evaluation, the metrics row, the checkpoint ([`RunCore::record`]) and the progress line;
//! 6. collapse detection on the fresh batch ([`crate::health`]): a collapse is logged as an
//!    error, flagged in `health/collapsed`, and handed to [`Wiring::health`].
//!
//! The loop is synchronous: it runs on the caller's thread in process and on a blocking thread
//! of the runtime distributed, where the wiring blocks on the runtime for its waits.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::time::Instant;

use indicatif::ProgressBar;
use mscv_algo::{Algo, PolicySnapshot};
use mscv_types::Batch;
use tokio_util::sync::CancellationToken;
use tracing::{error, info};

use crate::error::Error;
use crate::iteration::{Gathered, ModelInputs, RunCore};

/// The batch of one iteration and what getting it cost besides collection.
pub struct BatchIn {
    pub batch: Batch,
    /// Inserting into and assembling from replay, where the wiring can tell it apart from the
    /// wait for the actors (in process; 0 distributed, where it is part of that wait).
    pub replay_s: f64,
    /// Model training done while the batch was collected, where the loop waits for it (in
    /// process, `model_trainer.updates_before_batch`; 0 distributed, where it overlaps).
    pub model_s: f64,
}

/// Where a run's batches and model snapshots come from and where its policies go.
pub trait Wiring {
    /// The wiring's own failures; the core's convert into it.
    type Error: From<Error>;

    /// The batch of `batch_steps` steps of `policy` (the learner's current one, version v);
    /// `None` when the run was stopped meanwhile.
    fn batch(
        &mut self,
        core: &mut RunCore,
        policy: &PolicySnapshot,
    ) -> Result<Option<BatchIn>, Self::Error>;

    /// MSCV: the model trainer's networks for the batch of `policy`, once they have passed the
    /// update gate; `None` when the run was stopped meanwhile.
    fn model(
        &mut self,
        core: &mut RunCore,
        policy: &PolicySnapshot,
    ) -> Result<Option<ModelInputs>, Self::Error>;

    /// The networks [`Wiring::model`] returned left the range of the batch's data
    /// ([`RunCore::judge`]): `why` says which output and by how much. The distributed wiring
    /// skips that snapshot and waits for a newer one; the in-process wiring stops, since the
    /// networks are its own trainer's.
    fn refuse_model(&mut self, why: String) -> Result<(), Self::Error>;

    /// After every iteration: `collapse` says what collapsed on its fresh batch, or `None` when
    /// it was healthy. The in-process wiring rolls its model trainer back to the networks of
    /// the last healthy iteration; the distributed one reports it in `Status.health`.
    fn health(&mut self, core: &mut RunCore, collapse: Option<&str>) -> Result<(), Self::Error>;

    /// Policy v + 1 (`snapshot`), updated on `batch`, leaves the learner.
    fn publish(
        &mut self,
        core: &RunCore,
        snapshot: &PolicySnapshot,
        batch: &Batch,
    ) -> Result<(), Self::Error>;
}

/// Runs iterations until `cfg.iterations`, the target return, `stop`, or an error. The caller
/// finishes the run ([`RunCore::finish`]) whichever way this ends.
pub fn drive<W: Wiring>(
    core: &mut RunCore,
    wiring: &mut W,
    display: &Display,
    stop: &CancellationToken,
) -> Result<(), W::Error> {
    while !core.done() && !stop.is_cancelled() {
        let started = Instant::now();
        let policy = core.learner.snapshot().map_err(Error::from)?;
        let Some(got) = wiring.batch(core, &policy)? else {
            break;
        };
        let collect_s = (started.elapsed().as_secs_f64() - got.replay_s - got.model_s).max(0.0);
        let waited = Instant::now();
        let inputs = match core.algo {
            Algo::Mscv => match judged_model(core, wiring, &policy, &got.batch)? {
                Some(m) => Some(m),
                None => break,
            },
            Algo::Trpo => None,
        };
        let model_s = got.model_s + waited.elapsed().as_secs_f64();
        let batch = got.batch;
        let updated = core.update(&batch, inputs.as_ref())?;
        wiring.publish(core, &updated.snapshot, &batch)?;
        let gathered = Gathered {
            collect_s,
            replay_s: got.replay_s,
            model_s,
            started,
        };
        let recorded = core.record(&batch, &updated, gathered)?;
        if let Some(why) = &recorded.collapse {
            error!(iteration = recorded.iteration, "{why}");
        }
        wiring.health(core, recorded.collapse.as_deref())?;
        display.show(recorded.iteration, recorded.message);
        if recorded.reached {
            info!(iteration = recorded.iteration, "target return reached");
            break;
        }
    }
    Ok(())
}

/// The wiring's networks for the batch, once they are plausible on it; `None` when stopped.
fn judged_model<W: Wiring>(
    core: &mut RunCore,
    wiring: &mut W,
    policy: &PolicySnapshot,
    batch: &Batch,
) -> Result<Option<ModelInputs>, W::Error> {
    loop {
        let Some(m) = wiring.model(core, policy)? else {
            return Ok(None);
        };
        match core.judge(&m, batch) {
            Ok(()) => return Ok(Some(m)),
            Err(why) => wiring.refuse_model(why)?,
        }
    }
}

/// What the supervisor tells the progress bar.
#[derive(Debug, Default)]
pub struct ClusterHealth {
    pub actors: usize,
    pub actors_alive: AtomicUsize,
    pub restarts: AtomicU64,
}

impl ClusterHealth {
    fn describe(&self) -> String {
        let restarts = self.restarts.load(Ordering::Relaxed);
        let mut s = format!(
            "actors {}/{}",
            self.actors_alive.load(Ordering::Relaxed),
            self.actors
        );
        if restarts > 0 {
            s.push_str(&format!(" restarts {restarts}"));
        }
        s
    }
}

/// The progress bar (with the cluster's state, when there is one), or a log line per
/// iteration.
#[derive(Clone)]
pub struct Display {
    bar: Option<ProgressBar>,
    health: Option<Arc<ClusterHealth>>,
    message: Arc<std::sync::Mutex<String>>,
}

impl Display {
    /// A bar from `at` of `iterations` when `progress`, else log lines.
    pub fn new(
        progress: bool,
        iterations: u64,
        at: u64,
        health: Option<Arc<ClusterHealth>>,
    ) -> Display {
        let display = Display {
            bar: progress.then(|| crate::report::progress_bar(iterations, at)),
            health,
            message: Arc::new(std::sync::Mutex::new("waiting for the first batch".into())),
        };
        display.refresh();
        display
    }

    pub fn show(&self, iteration: u64, message: String) {
        match &self.bar {
            Some(b) => {
                b.set_position(iteration);
                *self.message.lock().unwrap_or_else(|e| e.into_inner()) = message;
                self.refresh();
            }
            None => {
                let cluster = self.health.as_ref().map(|h| h.describe());
                info!(iteration, cluster = cluster.as_deref(), "{message}");
            }
        }
    }

    /// Redraws the message with the cluster's current state.
    pub fn refresh(&self) {
        if let Some(b) = &self.bar {
            let message = self
                .message
                .lock()
                .unwrap_or_else(|e| e.into_inner())
                .clone();
            match &self.health {
                Some(h) => b.set_message(format!("{message} | {}", h.describe())),
                None => b.set_message(message),
            }
        }
    }

    pub fn bar(&self) -> Option<&ProgressBar> {
        self.bar.as_ref()
    }

    pub fn finish(&self) {
        if let Some(b) = &self.bar {
            b.finish();
        }
    }
}
