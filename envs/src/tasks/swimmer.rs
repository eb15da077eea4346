//! Swimmer-v5, mirroring `gymnasium/envs/mujoco/swimmer_v5.py` with its default arguments.

use super::{Data, Evaluation, StepInput};
use crate::numpy::{norm, sum_of_squares};
use crate::{EnvId, NamedValues};

const FORWARD_REWARD_WEIGHT: f64 = 1.0;
const CTRL_COST_WEIGHT: f64 = 1e-4;
pub(super) const RESET_NOISE_SCALE: f64 = 0.1;

/// `_get_obs`: `qpos[2:]` (x and y excluded), then `qvel`.
pub(super) fn observe(data: &Data, obs: &mut [f64]) {
    let (qpos, qvel) = (data.qpos(), data.qvel());
    let (position, velocity) = obs.split_at_mut(qpos.len() - 2);
    position.copy_from_slice(&qpos[2..]);
    velocity.copy_from_slice(qvel);
}

/// `step` and `_get_rew`. Never terminates.
pub(super) fn evaluate(step: &StepInput<'_>) -> Evaluation {
    let qpos = step.data.qpos();
    let after = [qpos[0], qpos[1]];
    let x_velocity = (after[0] - step.before[0]) / step.dt;
    let y_velocity = (after[1] - step.before[1]) / step.dt;

    let forward_reward = FORWARD_REWARD_WEIGHT * x_velocity;
    let ctrl_cost = CTRL_COST_WEIGHT * sum_of_squares(step.action);
    let reward = forward_reward - ctrl_cost;

    let id = EnvId::Swimmer;
    Evaluation {
        reward,
        terminated: false,
        terms: NamedValues::new(id.reward_terms(), [forward_reward, -ctrl_cost]),
        info: NamedValues::new(
            id.info_keys(),
            [after[0], after[1], norm(&after), x_velocity, y_velocity],
        ),
    }
}
