//! Collapse detection: what the run measures on each fresh batch, against bounds no healthy run
//! crosses. The bounds come from every run this project recorded (232 `metrics.csv` files
//! under `results/`, every task, both algorithms, every preset): the value function's explained
//! variance on the fresh batch never went below -3.1 and the model's one-step error
//! (`model/state_nmse_j1`) never above 0.23. A value function fitted to one poisoned segment
//! (rewards of 1e30) showed -22,364 the iteration after, and stayed between -10 and -1.2
//! million.
//!
//! The return is not a signal: healthy runs' batch returns fall below their best by up to 0.82
//! (Hopper) and 3.46 (Swimmer) of the progress made, more than the poisoned run's 0.2-0.45
//! (`results/faults/return-drops.py`, docs/FAULTS.md).

use mscv_algo::IterationStats;

/// Explained variance of the value function on the fresh batch below this: it has collapsed.
pub const VALUE_EV_FLOOR: f64 = -10.0;
/// The model's one-step state error, in units of the states' spread, above this: it has
/// collapsed.
pub const MODEL_NMSE_CEIL: f64 = 10.0;

/// What collapsed, and by how much, in words for the log and `Status.health`. `trainer_ev`
/// is the explained variance of the model trainer's value function on the fresh batch before
/// the learner refines its copy (NaN for TRPO); the update's own (after refinement, where the
/// estimator refines) is in `stats`.
pub fn collapse(stats: &IterationStats, trainer_ev: f64) -> Option<String> {
    for (whose, ev) in [
        ("the model trainer's value function", trainer_ev),
        (
            "the update's value function",
            stats.value_explained_variance,
        ),
    ] {
        if ev < VALUE_EV_FLOOR {
            return Some(format!(
                "value function collapsed: {whose} explains {ev:.3e} of the fresh batch's \
                 return variance, below {VALUE_EV_FLOOR} (healthy runs stay above -3.1)"
            ));
        }
    }
    if let Some(&e) = stats.model_state_nmse.first()
        && e > MODEL_NMSE_CEIL
    {
        return Some(format!(
            "dynamics model collapsed: one-step state error {e:.3e} (in units of the states' \
             spread), above {MODEL_NMSE_CEIL} (healthy runs stay below 0.23)"
        ));
    }
    None
}
