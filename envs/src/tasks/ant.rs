//! Ant-v5, mirroring `gymnasium/envs/mujoco/ant_v5.py` with its default arguments:
//! `include_cfrc_ext_in_observation=True`, `contact_force_range=(-1, 1)`, `main_body=1`,
//! `healthy_z_range=(0.2, 1.0)`, both x and y excluded from the observation.

use super::{Data, Evaluation, StepInput};
use crate::numpy::{clip, norm, pairwise_sum_by, sum_of_squares};
use crate::{EnvId, NamedValues};

const FORWARD_REWARD_WEIGHT: f64 = 1.0;
const CTRL_COST_WEIGHT: f64 = 0.5;
const CONTACT_COST_WEIGHT: f64 = 5e-4;
const HEALTHY_REWARD: f64 = 1.0;
const HEALTHY_Z_RANGE: (f64, f64) = (0.2, 1.0);
const CONTACT_FORCE_RANGE: (f64, f64) = (-1.0, 1.0);
/// The torso: `main_body=1` is a body id.
const MAIN_BODY: usize = 1;
/// Uniform noise of this half-width on qpos, normal noise of this deviation on qvel.
pub(super) const RESET_NOISE_SCALE: f64 = 0.1;

/// `data.body(main_body).xpos[:2]`: the torso's frame position, which after `mj_step` is the one
/// of the last substep's kinematics, not of the integrated `qpos`.
pub(super) fn positions(data: &Data) -> [f64; 2] {
    let xpos = data.xpos()[MAIN_BODY];
    [xpos[0], xpos[1]]
}

/// `_get_obs`: `qpos[2:]`, `qvel`, then `contact_forces[1:]` flattened: `cfrc_ext` of every body
/// but the world, clipped to the contact force range. `cfrc_ext` is filled by
/// `mj_rnePostConstraint`, which the env calls after stepping Ant; after a reset it is zero, as in
/// Gymnasium (`mj_resetData` clears it and `mj_forward` does not compute it).
pub(super) fn observe(data: &Data, obs: &mut [f64]) {
    let (qpos, qvel) = (data.qpos(), data.qvel());
    let (position, rest) = obs.split_at_mut(qpos.len() - 2);
    let (velocity, contact) = rest.split_at_mut(qvel.len());
    position.copy_from_slice(&qpos[2..]);
    velocity.copy_from_slice(qvel);
    let (low, high) = CONTACT_FORCE_RANGE;
    let forces = data.cfrc_ext()[1..].as_flattened();
    for (o, &f) in contact.iter_mut().zip(forces) {
        *o = clip(f, low, high);
    }
}

/// The torso height, obs[0] = qpos[2] (x and y are excluded); ant.xml starts it at 0.75.
pub(super) fn healthy_bounds() -> Vec<crate::spec::ObsBound> {
    vec![crate::spec::ObsBound {
        index: 0,
        lo: Some(HEALTHY_Z_RANGE.0),
        hi: Some(HEALTHY_Z_RANGE.1),
        reset: 0.75,
    }]
}

/// `is_healthy`: the state is finite and the torso height is inside the range, bounds included.
fn is_healthy(data: &Data) -> bool {
    let qpos = data.qpos();
    let finite = qpos.iter().chain(data.qvel()).all(|s| s.is_finite());
    finite && HEALTHY_Z_RANGE.0 <= qpos[2] && qpos[2] <= HEALTHY_Z_RANGE.1
}

/// `step` and `_get_rew`.
pub(super) fn evaluate(step: &StepInput<'_>) -> Evaluation {
    let data = step.data;
    let after = positions(data);
    let x_velocity = (after[0] - step.before[0]) / step.dt;
    let y_velocity = (after[1] - step.before[1]) / step.dt;
    let healthy = is_healthy(data);

    let forward_reward = x_velocity * FORWARD_REWARD_WEIGHT;
    let healthy_reward = if healthy { HEALTHY_REWARD } else { 0.0 };
    let rewards = forward_reward + healthy_reward;
    let ctrl_cost = CTRL_COST_WEIGHT * sum_of_squares(step.action);
    // `contact_cost` sums over all of `cfrc_ext`, the world body's row included: 14 x 6 = 84
    // values, which numpy adds with eight accumulators.
    let (low, high) = CONTACT_FORCE_RANGE;
    let forces = data.cfrc_ext().as_flattened();
    let contact_cost = CONTACT_COST_WEIGHT
        * pairwise_sum_by(forces, |f| {
            let c = clip(f, low, high);
            c * c
        });
    let costs = ctrl_cost + contact_cost;
    let reward = rewards - costs;

    let qpos = data.qpos();
    let id = EnvId::Ant;
    Evaluation {
        reward,
        terminated: !healthy,
        terms: NamedValues::new(
            id.reward_terms(),
            [forward_reward, -ctrl_cost, -contact_cost, healthy_reward],
        ),
        info: NamedValues::new(
            id.info_keys(),
            [qpos[0], qpos[1], norm(&qpos[..2]), x_velocity, y_velocity],
        ),
    }
}
