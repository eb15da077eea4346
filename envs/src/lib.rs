//! Gymnasium-exact MuJoCo v5 tasks and a vectorized stepper.
//!
//! Hopper-v5, Walker2d-v5, Swimmer-v5, Reacher-v5, HalfCheetah-v5 and Ant-v5 with their v5
//! defaults, reproducing `gymnasium.make(id)` of Gymnasium 1.4.0 on mujoco 3.17.0 bit for bit:
//! observations, rewards, the reward terms of `info`, `terminated`, and `truncated` from the
//! time limit. Only the reset noise's random stream is ours (seeded ChaCha8, same
//! distributions).
//!
//! ```no_run
//! let mut env = mscv_envs::make("Hopper-v5")?;
//! env.reset(Some(0));
//! let outcome = env.step(&[0.1, -0.2, 0.3])?;
//! println!("{:?} {} {:?}", env.obs(), outcome.reward, outcome.terms.get("reward_ctrl"));
//! # Ok::<(), mscv_envs::EnvError>(())
//! ```
//!
//! # Layout
//!
//! - [`spec`]: the registry: [`EnvId`] (parses `"Hopper-v5"`), its constants, and [`EnvSpec`].
//! - [`env`](mod@env): [`Env`], made by [`make`], [`make_with_assets`] or [`EnvBuilder`]; what every
//!   task shares, mirroring Gymnasium's `MujocoEnv` and `TimeLimit`.
//! - `tasks`: one file per task mirroring its `*_v5.py` (observation, reward, health, reset
//!   noise).
//! - [`numpy`]: numpy's summation and norm, whose order of operations the rewards depend on.
//! - [`outcome`]: [`StepOutcome`] and [`NamedValues`] (the reward terms and `info`).
//! - [`vec_env`]: [`VecEnv`], N environments on a thread pool with auto-reset.
//! - [`error`]: [`EnvError`], the crate's one error type.
//!
//! Model files are read from [`default_assets_dir`] (`$MSCV_ASSETS_DIR`, else the checkout's
//! `.deps/assets` from `scripts/setup.sh`, else [`env::INSTALLED_ASSETS_DIR`]).

pub mod env;
pub mod error;
pub mod numpy;
pub mod outcome;
pub mod spec;
mod tasks;
pub mod vec_env;

pub use env::{Env, EnvBuilder, default_assets_dir, load_model, make, make_with_assets};
pub use error::EnvError;
pub use outcome::{NamedValues, StepOutcome};
pub use spec::{EnvId, EnvSpec, ObsBound};
pub use vec_env::{VecEnv, env_rng};
