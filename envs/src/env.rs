//! One environment: making it, resetting it, stepping it.
//!
//! The parts every task shares mirror `gymnasium/envs/mujoco/mujoco_env.py` (`MujocoEnv`) and
//! the wrappers `gymnasium.make` adds (`TimeLimit`, and `OrderEnforcing`'s refusal to step before
//! a reset); the task-specific parts are in `tasks/`.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use mujoco_rs::error::MjModelError;
use mujoco_rs::prelude::{MjData, MjModel};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::tasks::{Data, StepInput, Task};
use crate::{EnvError, EnvId, EnvSpec, StepOutcome};

/// Where Docker images and system installs put the model files.
pub const INSTALLED_ASSETS_DIR: &str = "/usr/local/share/mscv/assets";

/// The folder the model files are read from when none is given: `$MSCV_ASSETS_DIR` at run time
/// if set, else the checkout's `.deps/assets` (the `MSCV_ASSETS_DIR` that `.cargo/config.toml`
/// gave the build) if it exists, else [`INSTALLED_ASSETS_DIR`].
pub fn default_assets_dir() -> PathBuf {
    if let Some(dir) = std::env::var_os("MSCV_ASSETS_DIR").filter(|d| !d.is_empty()) {
        return dir.into();
    }
    if let Some(dir) = option_env!("MSCV_ASSETS_DIR").map(PathBuf::from)
        && dir.is_dir()
    {
        return dir;
    }
    PathBuf::from(INSTALLED_ASSETS_DIR)
}

/// Makes the task `id` (`"Hopper-v5"`, ...) as `gymnasium.make(id)` does, with the model files
/// from [`default_assets_dir`].
pub fn make(id: &str) -> Result<Env, EnvError> {
    EnvBuilder::new(id.parse()?).build()
}

/// Like [`make`], with the model files from `dir`.
pub fn make_with_assets(id: &str, dir: impl AsRef<Path>) -> Result<Env, EnvError> {
    EnvBuilder::new(id.parse()?).assets_dir(dir).build()
}

/// Loads the MuJoCo model of `id` from `dir`. Models are immutable and `Send + Sync`: one
/// `Arc<MjModel>` can back any number of environments ([`EnvBuilder::build_with_model`]).
pub fn load_model(id: EnvId, dir: impl AsRef<Path>) -> Result<Arc<MjModel>, EnvError> {
    let path = dir.as_ref().join(id.model_file());
    if !path.is_file() {
        return Err(EnvError::ModelNotFound { path });
    }
    let model = MjModel::from_xml(&path).map_err(|err| EnvError::ModelLoad {
        message: match err {
            // MuJoCo's own message, without the wrapper's prefix
            MjModelError::LoadFailed(msg) => msg.trim().to_owned(),
            other => other.to_string(),
        },
        path: path.clone(),
    })?;
    Ok(Arc::new(model))
}

/// Options for making an environment; [`make`] is `EnvBuilder::new(id).build()`.
#[derive(Clone, Debug)]
pub struct EnvBuilder {
    id: EnvId,
    assets_dir: Option<PathBuf>,
    max_episode_steps: Option<usize>,
    seed: u64,
}

impl EnvBuilder {
    /// The defaults of `gymnasium.make(id)`.
    pub fn new(id: EnvId) -> Self {
        EnvBuilder {
            id,
            assets_dir: None,
            max_episode_steps: None,
            seed: 0,
        }
    }

    /// The task.
    pub fn id(&self) -> EnvId {
        self.id
    }

    /// Read the model file from `dir` instead of [`default_assets_dir`].
    pub fn assets_dir(mut self, dir: impl AsRef<Path>) -> Self {
        self.assets_dir = Some(dir.as_ref().to_owned());
        self
    }

    /// Truncate episodes after `steps` steps instead of the task's default, as
    /// `gymnasium.make(id, max_episode_steps=steps)` does. Must be at least 1.
    pub fn max_episode_steps(mut self, steps: usize) -> Self {
        self.max_episode_steps = Some(steps);
        self
    }

    /// Seed of the environment's own reset stream, used by `reset(None)` until a
    /// `reset(Some(seed))` reseeds it. Defaults to 0, so runs are reproducible unless asked
    /// otherwise.
    pub fn seed(mut self, seed: u64) -> Self {
        self.seed = seed;
        self
    }

    /// Loads the model this builder's environments use.
    pub fn load_model(&self) -> Result<Arc<MjModel>, EnvError> {
        match &self.assets_dir {
            Some(dir) => load_model(self.id, dir),
            None => load_model(self.id, default_assets_dir()),
        }
    }

    /// Loads the model and makes the environment. It must be reset before its first step.
    pub fn build(&self) -> Result<Env, EnvError> {
        self.build_with_model(self.load_model()?)
    }

    /// Makes the environment on an already loaded model, which must be the task's.
    pub fn build_with_model(&self, model: Arc<MjModel>) -> Result<Env, EnvError> {
        let id = self.id;
        let max_episode_steps = self
            .max_episode_steps
            .unwrap_or(id.default_max_episode_steps());
        if max_episode_steps == 0 {
            return Err(EnvError::InvalidOption(
                "max_episode_steps must be at least 1".into(),
            ));
        }
        let task = Task::new(id, &model).map_err(|detail| EnvError::ModelMismatch {
            id: id.name(),
            detail,
        })?;
        let (action_low, action_high) = model
            .actuator_ctrlrange()
            .iter()
            .map(|r| (r[0], r[1]))
            .unzip();
        let spec = EnvSpec {
            id,
            obs_dim: id.obs_dim(),
            act_dim: id.act_dim(),
            max_episode_steps,
            frame_skip: id.frame_skip(),
            // MujocoEnv.dt: model.opt.timestep * frame_skip
            dt: model.ffi().opt.timestep * id.frame_skip() as f64,
            action_low,
            action_high,
        };
        let data = MjData::new(model.clone());
        // MujocoEnv.__init__: init_qpos is the fresh data's qpos (the model's qpos0); init_qvel
        // is zero, which mj_resetData restores by itself.
        let init_qpos = data.qpos().to_vec();
        Ok(Env {
            reset_qpos: init_qpos.clone(),
            reset_qvel: vec![0.0; data.qvel().len()],
            obs: vec![0.0; spec.obs_dim],
            spec,
            task,
            model,
            data,
            init_qpos,
            rng: ChaCha8Rng::seed_from_u64(self.seed),
            elapsed_steps: 0,
            running: false,
        })
    }
}

/// One MuJoCo task, identical to `gymnasium.make(id)` of Gymnasium 1.4.0 with mujoco 3.17.0:
/// the same observations, rewards, reward terms and flags, bit for bit, for the same state and
/// actions (`envs/tests/parity.rs` checks this against recorded traces).
///
/// Stepping allocates nothing. Only the reset noise's random numbers differ from Gymnasium's:
/// they come from a seeded ChaCha8 stream instead of numpy's, with the same distributions.
pub struct Env {
    spec: EnvSpec,
    task: Task,
    model: Arc<MjModel>,
    data: Data,
    init_qpos: Vec<f64>,
    /// Buffers for the drawn reset state, so resets do not allocate either.
    reset_qpos: Vec<f64>,
    reset_qvel: Vec<f64>,
    obs: Vec<f64>,
    rng: ChaCha8Rng,
    elapsed_steps: usize,
    running: bool,
}

impl Env {
    /// Sizes, timing and action bounds.
    pub fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    /// The task.
    pub fn id(&self) -> EnvId {
        self.spec.id
    }

    /// The model, shareable with other environments of the same task.
    pub fn model(&self) -> &Arc<MjModel> {
        &self.model
    }

    /// The full simulation state, read-only (for rendering or diagnostics).
    pub fn data(&self) -> &MjData<Arc<MjModel>> {
        &self.data
    }

    /// The current observation: the one the last reset or step returned.
    pub fn obs(&self) -> &[f64] {
        &self.obs
    }

    /// Joint positions.
    pub fn qpos(&self) -> &[f64] {
        self.data.qpos()
    }

    /// Joint velocities.
    pub fn qvel(&self) -> &[f64] {
        self.data.qvel()
    }

    /// Steps taken since the last reset.
    pub fn elapsed_steps(&self) -> usize {
        self.elapsed_steps
    }

    /// False before the first reset and after the episode ended: `step` needs a reset first.
    pub fn is_running(&self) -> bool {
        self.running
    }

    /// Starts an episode, as `env.reset(seed=seed)`: `Some(seed)` reseeds the environment's reset
    /// stream first, `None` continues it. Returns the first observation.
    pub fn reset(&mut self, seed: Option<u64>) -> &[f64] {
        if let Some(seed) = seed {
            self.rng = ChaCha8Rng::seed_from_u64(seed);
        }
        self.draw_reset_state(None::<&mut ChaCha8Rng>);
        self.apply_reset_state();
        &self.obs
    }

    /// Starts an episode with the reset noise drawn from `rng`. Returns the first observation.
    pub fn reset_with_rng<R: Rng + ?Sized>(&mut self, rng: &mut R) -> &[f64] {
        self.draw_reset_state(Some(rng));
        self.apply_reset_state();
        &self.obs
    }

    /// `reset_model`'s draw: the task's noise around init_qpos and init_qvel (zero), from `rng`
    /// or else the environment's own stream, into the reset buffers.
    fn draw_reset_state<R: Rng + ?Sized>(&mut self, rng: Option<&mut R>) {
        self.reset_qpos.copy_from_slice(&self.init_qpos);
        self.reset_qvel.fill(0.0);
        let (qpos, qvel) = (&mut self.reset_qpos, &mut self.reset_qvel);
        match rng {
            Some(rng) => self.task.reset_noise(rng, qpos, qvel),
            None => self.task.reset_noise(&mut self.rng, qpos, qvel),
        }
    }

    /// MujocoEnv.reset: mj_resetData, then set_state with the drawn state.
    fn apply_reset_state(&mut self) {
        self.data.reset();
        self.data.qpos_mut().copy_from_slice(&self.reset_qpos);
        self.data.qvel_mut().copy_from_slice(&self.reset_qvel);
        self.finish_reset();
    }

    /// Starts an episode from a given state, as Gymnasium's reset does once `reset_model` has
    /// drawn it: `mj_resetData`, then `set_state(qpos, qvel)` (copy, `mj_forward`). This is how
    /// recorded Gymnasium episodes are replayed. On an error nothing changes.
    pub fn reset_to_state(&mut self, qpos: &[f64], qvel: &[f64]) -> Result<&[f64], EnvError> {
        check_finite("qpos", qpos, self.reset_qpos.len())?;
        check_finite("qvel", qvel, self.reset_qvel.len())?;
        self.data.reset();
        self.data.qpos_mut().copy_from_slice(qpos);
        self.data.qvel_mut().copy_from_slice(qvel);
        self.finish_reset();
        Ok(&self.obs)
    }

    /// Starts an episode from the state `obs` stands for (see the tasks' `state_from_obs`):
    /// the environment as its own exact model, stepped from any observation it has produced.
    /// Ant cannot ([`EnvError::NotFromObservation`]). On an error nothing changes.
    pub fn reset_to_obs(&mut self, obs: &[f64]) -> Result<&[f64], EnvError> {
        check_finite("observation", obs, self.spec.obs_dim)?;
        let (mut qpos, mut qvel) = (self.reset_qpos.clone(), self.reset_qvel.clone());
        if !self.task.state_from_obs(obs, &mut qpos, &mut qvel) {
            return Err(EnvError::NotFromObservation {
                id: self.spec.id.name(),
            });
        }
        self.reset_to_state(&qpos, &qvel)
    }

    /// `set_state`'s `mj_forward`, the first observation, and the TimeLimit counter.
    fn finish_reset(&mut self) {
        self.data.forward();
        self.task.observe(&self.data, &mut self.obs);
        self.elapsed_steps = 0;
        self.running = true;
    }

    /// Applies `action` for one environment step (`frame_skip` MuJoCo steps) and scores it; the
    /// new observation is [`obs`](Self::obs).
    ///
    /// The action is not clipped, as in Gymnasium: MuJoCo clamps the controls to the actuators'
    /// `ctrlrange`, and the control cost is computed on the raw action. Errors (wrong length,
    /// NaN or infinite entries, no episode running) leave the environment untouched.
    pub fn step(&mut self, action: &[f64]) -> Result<StepOutcome, EnvError> {
        if !self.running {
            return Err(EnvError::NeedsReset);
        }
        check_finite("action", action, self.spec.act_dim)?;

        let before = self.task.positions(&self.data);
        // MujocoEnv._step_mujoco_simulation: ctrl, then mj_step(nstep=frame_skip), which the
        // Python bindings run as that many mj_step calls.
        self.data.ctrl_mut().copy_from_slice(action);
        for _ in 0..self.spec.frame_skip {
            self.data.step();
        }
        if self.task.needs_contact_forces() {
            // Gymnasium then calls mj_rnePostConstraint for every task; it only fills cacc,
            // cfrc_int and cfrc_ext, which mj_step does not read, so only a task that observes
            // cfrc_ext (Ant, in its observation and contact cost) needs it.
            self.data.rne_post_constraint();
        }
        self.task.observe(&self.data, &mut self.obs);
        let eval = self.task.evaluate(&StepInput {
            data: &self.data,
            action,
            before,
            dt: self.spec.dt,
            init_qpos: &self.init_qpos,
        });

        // TimeLimit: truncated on the last allowed step, whether or not the task terminated.
        self.elapsed_steps += 1;
        let truncated = self.elapsed_steps >= self.spec.max_episode_steps;
        self.running = !(eval.terminated || truncated);
        Ok(StepOutcome {
            reward: eval.reward,
            terminated: eval.terminated,
            truncated,
            terms: eval.terms,
            info: eval.info,
        })
    }
}

impl std::fmt::Debug for Env {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Env")
            .field("spec", &self.spec)
            .field("elapsed_steps", &self.elapsed_steps)
            .field("running", &self.running)
            .finish_non_exhaustive()
    }
}

/// Checks that `values` has `expected` entries, all finite.
pub(crate) fn check_finite(
    what: &'static str,
    values: &[f64],
    expected: usize,
) -> Result<(), EnvError> {
    if values.len() != expected {
        return Err(EnvError::Length {
            what,
            expected,
            got: values.len(),
        });
    }
    match values.iter().position(|v| !v.is_finite()) {
        Some(index) => Err(EnvError::NonFinite {
            what,
            index,
            value: values[index],
        }),
        None => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn check_finite_reports_length_before_values() {
        let err = check_finite("action", &[f64::NAN], 2).unwrap_err();
        assert!(
            matches!(
                err,
                EnvError::Length {
                    expected: 2,
                    got: 1,
                    ..
                }
            ),
            "{err}"
        );
    }

    #[test]
    fn check_finite_names_the_first_bad_entry() {
        let err = check_finite("action", &[0.0, f64::INFINITY, f64::NAN], 3).unwrap_err();
        assert!(matches!(err, EnvError::NonFinite { index: 1, .. }), "{err}");
        assert_eq!(err.to_string(), "action[1] is inf; values must be finite");
        assert!(check_finite("action", &[0.0, -1e300], 2).is_ok());
    }
}
