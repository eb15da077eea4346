//! HalfCheetah-v5, mirroring `gymnasium/envs/mujoco/half_cheetah_v5.py` with its default
//! arguments.

use super::{Data, Evaluation, StepInput};
use crate::numpy::sum_of_squares;
use crate::{EnvId, NamedValues};

const FORWARD_REWARD_WEIGHT: f64 = 1.0;
const CTRL_COST_WEIGHT: f64 = 0.1;
/// Uniform noise of this half-width on qpos, normal noise of this deviation on qvel.
pub(super) const RESET_NOISE_SCALE: f64 = 0.1;

/// `_get_obs`: `qpos[1:]` (x excluded), then `qvel`, unclipped.
pub(super) fn observe(data: &Data, obs: &mut [f64]) {
    let (qpos, qvel) = (data.qpos(), data.qvel());
    let (position, velocity) = obs.split_at_mut(qpos.len() - 1);
    position.copy_from_slice(&qpos[1..]);
    velocity.copy_from_slice(qvel);
}

/// `step` and `_get_rew`. Never terminates.
pub(super) fn evaluate(step: &StepInput<'_>) -> Evaluation {
    let x_position_after = step.data.qpos()[0];
    let x_velocity = (x_position_after - step.before[0]) / step.dt;

    let forward_reward = FORWARD_REWARD_WEIGHT * x_velocity;
    let ctrl_cost = CTRL_COST_WEIGHT * sum_of_squares(step.action);
    let reward = forward_reward - ctrl_cost;

    let id = EnvId::HalfCheetah;
    Evaluation {
        reward,
        terminated: false,
        terms: NamedValues::new(id.reward_terms(), [forward_reward, -ctrl_cost]),
        info: NamedValues::new(id.info_keys(), [x_position_after, x_velocity]),
    }
}
