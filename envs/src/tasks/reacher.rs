//! Reacher-v5, mirroring `gymnasium/envs/mujoco/reacher_v5.py` with its default arguments.

use mujoco_rs::prelude::{MjModel, MjtObjBase};
use rand::Rng;

use super::{Data, Evaluation, StepInput, uniform};
use crate::numpy::{norm, sum_of_squares};
use crate::{EnvId, NamedValues};

const REWARD_DIST_WEIGHT: f64 = 1.0;
const REWARD_CONTROL_WEIGHT: f64 = 1.0;

/// The bodies `get_body_com` reads, looked up once (MuJoCo's named views allocate).
#[derive(Clone, Debug)]
pub(crate) struct Bodies {
    fingertip: usize,
    target: usize,
}

impl Bodies {
    pub(super) fn find(model: &MjModel) -> Result<Bodies, String> {
        let body = |name: &str| {
            model
                .name_to_id(MjtObjBase::mjOBJ_BODY, name)
                .ok_or_else(|| format!("no body named '{name}'"))
        };
        Ok(Bodies {
            fingertip: body("fingertip")?,
            target: body("target")?,
        })
    }

    /// `get_body_com("fingertip") - get_body_com("target")`: body frame positions (`xpos`).
    fn fingertip_to_target(&self, data: &Data) -> [f64; 3] {
        let xpos = data.xpos();
        let (f, t) = (xpos[self.fingertip], xpos[self.target]);
        [f[0] - t[0], f[1] - t[1], f[2] - t[2]]
    }
}

/// `_get_obs`: `cos(qpos[:2])`, `sin(qpos[:2])`, `qpos[2:]` (the target), `qvel[:2]`, and the
/// first two coordinates of fingertip minus target.
pub(super) fn observe(bodies: &Bodies, data: &Data, obs: &mut [f64]) {
    let (qpos, qvel) = (data.qpos(), data.qvel());
    let vec = bodies.fingertip_to_target(data);
    obs[0] = qpos[0].cos();
    obs[1] = qpos[1].cos();
    obs[2] = qpos[0].sin();
    obs[3] = qpos[1].sin();
    obs[4..6].copy_from_slice(&qpos[2..4]);
    obs[6..8].copy_from_slice(&qvel[..2]);
    obs[8..10].copy_from_slice(&vec[..2]);
}

/// `step` and `_get_rew`. Never terminates; `info` holds the two reward terms only.
pub(super) fn evaluate(bodies: &Bodies, step: &StepInput<'_>) -> Evaluation {
    let vec = bodies.fingertip_to_target(step.data);
    let reward_dist = -norm(&vec) * REWARD_DIST_WEIGHT;
    let reward_ctrl = -sum_of_squares(step.action) * REWARD_CONTROL_WEIGHT;
    let reward = reward_dist + reward_ctrl;

    let id = EnvId::Reacher;
    Evaluation {
        reward,
        terminated: false,
        terms: NamedValues::new(id.reward_terms(), [reward_dist, reward_ctrl]),
        info: NamedValues::zeros(id.info_keys()),
    }
}

/// `reset_model`: arm joints uniform in +-0.1 around `init_qpos`, the target (last two qpos)
/// uniform in the disk of radius 0.2 by rejection from the square, arm velocities uniform in
/// +-0.005 and target velocities zero. Draws in Gymnasium's order: qpos, goal tries, qvel.
pub(super) fn reset_noise<R: Rng + ?Sized>(rng: &mut R, qpos: &mut [f64], qvel: &mut [f64]) {
    for q in qpos.iter_mut() {
        *q += uniform(rng, -0.1, 0.1);
    }
    let goal = loop {
        let goal = [uniform(rng, -0.2, 0.2), uniform(rng, -0.2, 0.2)];
        if norm(&goal) < 0.2 {
            break goal;
        }
    };
    let nq = qpos.len();
    qpos[nq - 2..].copy_from_slice(&goal);
    for v in qvel.iter_mut() {
        *v += uniform(rng, -0.005, 0.005);
    }
    let nv = qvel.len();
    qvel[nv - 2..].fill(0.0);
}
