//! Hopper-v5, mirroring `gymnasium/envs/mujoco/hopper_v5.py` with its default arguments.

use super::{Data, Evaluation, StepInput};
use crate::numpy::{clip, sum_of_squares};
use crate::{EnvId, NamedValues};

const FORWARD_REWARD_WEIGHT: f64 = 1.0;
const CTRL_COST_WEIGHT: f64 = 1e-3;
const HEALTHY_REWARD: f64 = 1.0;
const HEALTHY_STATE_RANGE: (f64, f64) = (-100.0, 100.0);
const HEALTHY_Z_RANGE: (f64, f64) = (0.7, f64::INFINITY);
const HEALTHY_ANGLE_RANGE: (f64, f64) = (-0.2, 0.2);
pub(super) const RESET_NOISE_SCALE: f64 = 5e-3;
/// `_get_obs` clips the velocities; Walker2d-v5 does the same.
const VELOCITY_CLIP: f64 = 10.0;

/// `_get_obs`: `qpos[1:]` (the x position is excluded), then `clip(qvel, -10, 10)`.
/// Shared with Walker2d-v5, whose `_get_obs` is the same.
pub(super) fn observe(data: &Data, obs: &mut [f64]) {
    let (qpos, qvel) = (data.qpos(), data.qvel());
    let (position, velocity) = obs.split_at_mut(qpos.len() - 1);
    position.copy_from_slice(&qpos[1..]);
    for (o, &v) in velocity.iter_mut().zip(qvel) {
        *o = clip(v, -VELOCITY_CLIP, VELOCITY_CLIP);
    }
}

/// `is_healthy`: every state entry but x and z strictly inside the state range, z and the torso
/// angle strictly inside theirs.
fn is_healthy(data: &Data) -> bool {
    let qpos = data.qpos();
    let (z, angle) = (qpos[1], qpos[2]);
    let (min_state, max_state) = HEALTHY_STATE_RANGE;
    let healthy_state = qpos[2..]
        .iter()
        .chain(data.qvel())
        .all(|&s| min_state < s && s < max_state);
    let healthy_z = HEALTHY_Z_RANGE.0 < z && z < HEALTHY_Z_RANGE.1;
    let healthy_angle = HEALTHY_ANGLE_RANGE.0 < angle && angle < HEALTHY_ANGLE_RANGE.1;
    healthy_state && healthy_z && healthy_angle
}

/// The torso height (obs[0] = qpos[1]) and angle (obs[1] = qpos[2]) ranges; hopper.xml starts
/// the torso at height 1.25, upright.
pub(super) fn healthy_bounds() -> Vec<crate::spec::ObsBound> {
    let bound = |index, (lo, hi): (f64, f64), reset| crate::spec::ObsBound {
        index,
        lo: lo.is_finite().then_some(lo),
        hi: hi.is_finite().then_some(hi),
        reset,
    };
    vec![
        bound(0, HEALTHY_Z_RANGE, 1.25),
        bound(1, HEALTHY_ANGLE_RANGE, 0.0),
    ]
}

/// `step` and `_get_rew`.
pub(super) fn evaluate(step: &StepInput<'_>) -> Evaluation {
    forward_and_survive(step, EnvId::Hopper, is_healthy(step.data))
}

/// The reward, termination and `info` Hopper-v5 and Walker2d-v5 share (their `step` and
/// `_get_rew` are the same; only `is_healthy` differs).
pub(super) fn forward_and_survive(step: &StepInput<'_>, id: EnvId, healthy: bool) -> Evaluation {
    let qpos = step.data.qpos();
    let x_position_after = qpos[0];
    let x_velocity = (x_position_after - step.before[0]) / step.dt;

    let forward_reward = FORWARD_REWARD_WEIGHT * x_velocity;
    // `is_healthy * healthy_reward`: a bool times a float
    let healthy_reward = if healthy { HEALTHY_REWARD } else { 0.0 };
    let rewards = forward_reward + healthy_reward;
    let ctrl_cost = CTRL_COST_WEIGHT * sum_of_squares(step.action);
    let reward = rewards - ctrl_cost;

    Evaluation {
        reward,
        // terminate_when_unhealthy defaults to True
        terminated: !healthy,
        terms: NamedValues::new(
            id.reward_terms(),
            [forward_reward, -ctrl_cost, healthy_reward],
        ),
        info: NamedValues::new(
            id.info_keys(),
            [x_position_after, qpos[1] - step.init_qpos[1], x_velocity],
        ),
    }
}
