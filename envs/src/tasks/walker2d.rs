//! Walker2d-v5, mirroring `gymnasium/envs/mujoco/walker2d_v5.py` with its default arguments.
//!
//! Its observation, reward, `info` and reset noise are Hopper-v5's (`hopper.rs`); only the
//! health check differs.

use super::hopper::forward_and_survive;
use super::{Data, Evaluation, StepInput};
use crate::EnvId;

const HEALTHY_Z_RANGE: (f64, f64) = (0.8, 2.0);
const HEALTHY_ANGLE_RANGE: (f64, f64) = (-1.0, 1.0);

/// Hopper-v5's observation layout: height obs[0], angle obs[1]; walker2d_v5.xml starts the
/// torso at height 1.25, upright.
pub(super) fn healthy_bounds() -> Vec<crate::spec::ObsBound> {
    let bound = |index, (lo, hi): (f64, f64), reset| crate::spec::ObsBound {
        index,
        lo: Some(lo),
        hi: Some(hi),
        reset,
    };
    vec![
        bound(0, HEALTHY_Z_RANGE, 1.25),
        bound(1, HEALTHY_ANGLE_RANGE, 0.0),
    ]
}

/// `is_healthy`: torso height and angle strictly inside their ranges (no state range, unlike
/// Hopper-v5).
fn is_healthy(data: &Data) -> bool {
    let qpos = data.qpos();
    let (z, angle) = (qpos[1], qpos[2]);
    let healthy_z = HEALTHY_Z_RANGE.0 < z && z < HEALTHY_Z_RANGE.1;
    let healthy_angle = HEALTHY_ANGLE_RANGE.0 < angle && angle < HEALTHY_ANGLE_RANGE.1;
    healthy_z && healthy_angle
}

/// `step` and `_get_rew`.
pub(super) fn evaluate(step: &StepInput<'_>) -> Evaluation {
    forward_and_survive(step, EnvId::Walker2d, is_healthy(step.data))
}
