//! The six tasks: observation, reward, termination and reset noise, one file per Gymnasium file.
//!
//! Each submodule mirrors `gymnasium/envs/mujoco/<task>_v5.py` of Gymnasium 1.4.0 with its v5
//! default keyword arguments, written in the same order of floating-point operations so results
//! are identical bit for bit. What all tasks share (`MujocoEnv` in `mujoco_env.py`: set-up,
//! `do_simulation`, `set_state`) lives in [`crate::env`].

mod ant;
mod half_cheetah;
mod hopper;
mod reacher;
mod swimmer;
mod walker2d;

use std::sync::Arc;

use mujoco_rs::prelude::{MjData, MjModel};
use rand::Rng;

use crate::{EnvId, NamedValues};

/// The simulation state of one environment.
pub(crate) type Data = MjData<Arc<MjModel>>;

/// Task-specific parts of an environment; everything else is common.
#[derive(Clone, Debug)]
pub(crate) enum Task {
    Hopper,
    Walker2d,
    Swimmer,
    Reacher(reacher::Bodies),
    HalfCheetah,
    Ant,
}

/// What a task needs to score a step.
pub(crate) struct StepInput<'a> {
    pub data: &'a Data,
    /// The raw action, as passed (not clamped).
    pub action: &'a [f64],
    /// [`Task::positions`] before the step.
    pub before: [f64; 2],
    /// Seconds per environment step.
    pub dt: f64,
    /// The model's `qpos0` (Gymnasium's `init_qpos`).
    pub init_qpos: &'a [f64],
}

/// A scored step.
pub(crate) struct Evaluation {
    pub reward: f64,
    pub terminated: bool,
    pub terms: NamedValues,
    pub info: NamedValues,
}

impl Task {
    /// The task for `id`, with the ids of the bodies it reads looked up in `model`; an error
    /// says how the model differs from the one the task was written for.
    pub fn new(id: EnvId, model: &MjModel) -> Result<Task, String> {
        let m = model.ffi();
        let found = [m.nq, m.nv, m.nu, m.nbody, m.na].map(|n| n as usize);
        let expected = layout(id);
        if found != expected {
            return Err(format!(
                "expected (nq, nv, nu, nbody, na) = {expected:?}, found {found:?}"
            ));
        }
        Ok(match id {
            EnvId::Hopper => Task::Hopper,
            EnvId::Walker2d => Task::Walker2d,
            EnvId::Swimmer => Task::Swimmer,
            EnvId::Reacher => Task::Reacher(reacher::Bodies::find(model)?),
            EnvId::HalfCheetah => Task::HalfCheetah,
            EnvId::Ant => Task::Ant,
        })
    }

    /// Whether the observation or reward reads `cfrc_ext`, which MuJoCo only computes in
    /// `mj_rnePostConstraint`. Gymnasium calls that after every step of every task
    /// (`MujocoEnv._step_mujoco_simulation`); it changes nothing the next step reads, so only the
    /// tasks that read its output pay for it.
    pub fn needs_contact_forces(&self) -> bool {
        matches!(self, Task::Ant)
    }

    /// The positions a step's velocities are measured from, read before and after it.
    pub fn positions(&self, data: &Data) -> [f64; 2] {
        match self {
            Task::Hopper | Task::Walker2d | Task::HalfCheetah => [data.qpos()[0], 0.0],
            Task::Swimmer => [data.qpos()[0], data.qpos()[1]],
            Task::Reacher(_) => [0.0, 0.0],
            Task::Ant => ant::positions(data),
        }
    }

    /// Writes the observation (`_get_obs`) into `obs`.
    pub fn observe(&self, data: &Data, obs: &mut [f64]) {
        match self {
            Task::Hopper | Task::Walker2d => hopper::observe(data, obs),
            Task::Swimmer => swimmer::observe(data, obs),
            Task::Reacher(bodies) => reacher::observe(bodies, data, obs),
            Task::HalfCheetah => half_cheetah::observe(data, obs),
            Task::Ant => ant::observe(data, obs),
        }
    }

    /// The simulation state an observation stands for, written into `qpos` and `qvel`: the
    /// inverse of [`observe`](Self::observe) on every state the task can reach, with the
    /// positions the observation leaves out (the x, or x and y, of a robot whose dynamics and
    /// reward do not depend on them) set to 0, Reacher's angles from their cosines and sines
    /// and its target at rest. Where `observe` clips (Hopper's and Walker2d's velocities at
    /// +-10), the clipped value is what comes back. False for Ant, whose forward reward reads
    /// the torso's position from the previous MuJoCo step's forward pass (Gymnasium's
    /// `xpos` before `do_simulation`), which no observation holds.
    pub fn state_from_obs(&self, obs: &[f64], qpos: &mut [f64], qvel: &mut [f64]) -> bool {
        let (nq, nv) = (qpos.len(), qvel.len());
        let skip = match self {
            Task::Hopper | Task::Walker2d | Task::HalfCheetah => 1,
            Task::Swimmer => 2,
            Task::Ant => return false,
            Task::Reacher(_) => {
                qpos[0] = obs[2].atan2(obs[0]);
                qpos[1] = obs[3].atan2(obs[1]);
                qpos[2..4].copy_from_slice(&obs[4..6]);
                qvel[..2].copy_from_slice(&obs[6..8]);
                qvel[2..].fill(0.0);
                return true;
            }
        };
        qpos[..skip].fill(0.0);
        qpos[skip..].copy_from_slice(&obs[..nq - skip]);
        qvel.copy_from_slice(&obs[nq - skip..nq - skip + nv]);
        true
    }

    /// Scores a step (`step` after `do_simulation`: `_get_rew`, `is_healthy`, `info`).
    pub fn evaluate(&self, step: &StepInput<'_>) -> Evaluation {
        match self {
            Task::Hopper => hopper::evaluate(step),
            Task::Walker2d => walker2d::evaluate(step),
            Task::Swimmer => swimmer::evaluate(step),
            Task::Reacher(bodies) => reacher::evaluate(bodies, step),
            Task::HalfCheetah => half_cheetah::evaluate(step),
            Task::Ant => ant::evaluate(step),
        }
    }

    /// Adds the reset noise (`reset_model`) to `qpos` and `qvel`, which hold `init_qpos` and
    /// `init_qvel` (the state `mj_resetData` leaves).
    pub fn reset_noise<R: Rng + ?Sized>(&self, rng: &mut R, qpos: &mut [f64], qvel: &mut [f64]) {
        match self {
            Task::Hopper | Task::Walker2d => {
                uniform_noise(rng, hopper::RESET_NOISE_SCALE, qpos);
                uniform_noise(rng, hopper::RESET_NOISE_SCALE, qvel);
            }
            Task::Swimmer => {
                uniform_noise(rng, swimmer::RESET_NOISE_SCALE, qpos);
                uniform_noise(rng, swimmer::RESET_NOISE_SCALE, qvel);
            }
            Task::Reacher(_) => reacher::reset_noise(rng, qpos, qvel),
            Task::HalfCheetah => {
                uniform_noise(rng, half_cheetah::RESET_NOISE_SCALE, qpos);
                normal_noise(rng, half_cheetah::RESET_NOISE_SCALE, qvel);
            }
            Task::Ant => {
                uniform_noise(rng, ant::RESET_NOISE_SCALE, qpos);
                normal_noise(rng, ant::RESET_NOISE_SCALE, qvel);
            }
        }
    }
}

/// `(nq, nv, nu, nbody, na)` of the Gymnasium 1.4.0 model files; the observation layouts
/// depend on them.
fn layout(id: EnvId) -> [usize; 5] {
    match id {
        EnvId::Hopper => [6, 6, 3, 5, 0],
        EnvId::Walker2d => [9, 9, 6, 8, 0],
        EnvId::Swimmer => [5, 5, 2, 4, 0],
        EnvId::Reacher => [4, 4, 2, 5, 0],
        EnvId::HalfCheetah => [9, 9, 6, 8, 0],
        EnvId::Ant => [15, 14, 8, 14, 0],
    }
}

/// One draw of numpy's `uniform(low, high)`, which computes `low + (high - low) * u` with `u` a
/// 53-bit float in `[0, 1)`. Our stream is ChaCha's, not numpy's: the distribution is the same,
/// the numbers are not.
pub(crate) fn uniform<R: Rng + ?Sized>(rng: &mut R, low: f64, high: f64) -> f64 {
    low + (high - low) * rng.random::<f64>()
}

/// `x = init + np_random.uniform(-scale, scale, size)`, elementwise in place.
fn uniform_noise<R: Rng + ?Sized>(rng: &mut R, scale: f64, x: &mut [f64]) {
    for v in x {
        *v += uniform(rng, -scale, scale);
    }
}

/// `x = init + scale * np_random.standard_normal(size)`, elementwise in place.
fn normal_noise<R: Rng + ?Sized>(rng: &mut R, scale: f64, x: &mut [f64]) {
    for v in x {
        let z: f64 = rng.sample(rand_distr::StandardNormal);
        *v += scale * z;
    }
}

/// [`crate::EnvId::healthy_bounds`], from each task's own constants.
pub(crate) fn healthy_bounds(id: crate::EnvId) -> Vec<crate::spec::ObsBound> {
    use crate::EnvId;
    match id {
        EnvId::Hopper => hopper::healthy_bounds(),
        EnvId::Walker2d => walker2d::healthy_bounds(),
        EnvId::Ant => ant::healthy_bounds(),
        EnvId::Swimmer | EnvId::Reacher | EnvId::HalfCheetah => Vec::new(),
    }
}
