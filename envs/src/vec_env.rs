//! N environments of one task stepped together on a dedicated thread pool.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::env::check_finite;
use crate::{Env, EnvBuilder, EnvError, EnvSpec};

/// The reset stream of environment `index` of a [`VecEnv`] seeded with `base_seed`: ChaCha8
/// keyed by `base_seed`, on stream `index`. Streams of one key are independent, so each
/// environment's resets depend on its index and the base seed only, not on the thread count or
/// on the other environments. Stream 0 is `ChaCha8Rng::seed_from_u64(base_seed)`, the stream of
/// `Env::reset(Some(base_seed))`.
pub fn env_rng(base_seed: u64, index: usize) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(base_seed);
    rng.set_stream(index as u64);
    rng
}

/// One environment's slot and output rows, as the step loop zips them.
type Row<'a> = (
    (((&'a mut Slot, &'a mut [f64]), &'a mut [f64]), &'a [f64]),
    (&'a mut f64, (&'a mut bool, &'a mut bool)),
);

/// Steps one environment and writes its row; an ended episode is reset from the slot's stream.
fn step_slot(
    slot: &mut Slot,
    obs: &mut [f64],
    final_obs: &mut [f64],
    action: &[f64],
    reward: &mut f64,
    terminated: &mut bool,
    truncated: &mut bool,
) {
    let outcome = match slot.env.step(action) {
        Ok(outcome) => outcome,
        // The batch was checked and every env is running (ended ones were reset), so this
        // cannot happen.
        Err(err) => unreachable!("checked step failed: {err}"),
    };
    *reward = outcome.reward;
    *terminated = outcome.terminated;
    *truncated = outcome.truncated;
    slot.episode_return += outcome.reward;
    slot.episode_length += 1;
    if outcome.done() {
        final_obs.copy_from_slice(slot.env.obs());
        obs.copy_from_slice(slot.env.reset_with_rng(&mut slot.rng));
    } else {
        obs.copy_from_slice(slot.env.obs());
    }
}

/// One environment and its reset stream.
struct Slot {
    env: Env,
    rng: ChaCha8Rng,
    episode_return: f64,
    episode_length: usize,
}

/// `num_envs` environments of one task, sharing one `Arc<MjModel>`, each with its own
/// simulation state, stepped in parallel on a dedicated rayon pool of `threads` threads (with
/// one thread, on the calling thread: a pool would only add a hand-off to every step).
///
/// Results land in preallocated buffers, one row per environment; stepping allocates nothing.
/// An environment whose episode ends (terminated or truncated) is reset at once from its own
/// stream ([`env_rng`]), so [`obs`](Self::obs) always holds the observation to act on, and the
/// episode's true last observation, needed to bootstrap a truncated episode, is kept in
/// [`final_obs`](Self::final_obs). Results are identical whatever the thread count.
pub struct VecEnv {
    spec: EnvSpec,
    slots: Vec<Slot>,
    /// The workers; none for one thread, which steps on the caller.
    pool: Option<rayon::ThreadPool>,
    threads: usize,
    obs: Vec<f64>,
    final_obs: Vec<f64>,
    rewards: Vec<f64>,
    terminated: Vec<bool>,
    truncated: Vec<bool>,
    episode_returns: Vec<f64>,
    episode_lengths: Vec<usize>,
    finished_returns: Vec<f64>,
    finished_lengths: Vec<usize>,
}

impl VecEnv {
    /// Makes `num_envs` environments from `builder` (loading its model once) on `threads`
    /// threads, and resets each from [`env_rng`]`(base_seed, index)`.
    pub fn new(
        builder: &EnvBuilder,
        num_envs: usize,
        threads: usize,
        base_seed: u64,
    ) -> Result<VecEnv, EnvError> {
        if num_envs == 0 || threads == 0 {
            return Err(EnvError::InvalidOption(format!(
                "a vec env needs at least one env and one thread, got {num_envs} envs and {threads} threads"
            )));
        }
        let model = builder.load_model()?;
        let slots = (0..num_envs)
            .map(|index| {
                Ok(Slot {
                    env: builder.build_with_model(model.clone())?,
                    rng: env_rng(base_seed, index),
                    episode_return: 0.0,
                    episode_length: 0,
                })
            })
            .collect::<Result<Vec<_>, EnvError>>()?;
        let pool = if threads > 1 {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .thread_name(|i| format!("vec-env-{i}"))
                .build()
                .map_err(|err| EnvError::ThreadPool(err.to_string()))?;
            Some(pool)
        } else {
            None
        };
        let spec = slots[0].env.spec().clone();
        let (d, n) = (spec.obs_dim, num_envs);
        let mut vec_env = VecEnv {
            spec,
            slots,
            pool,
            threads,
            obs: vec![0.0; n * d],
            final_obs: vec![0.0; n * d],
            rewards: vec![0.0; n],
            terminated: vec![false; n],
            truncated: vec![false; n],
            episode_returns: vec![0.0; n],
            episode_lengths: vec![0; n],
            finished_returns: vec![0.0; n],
            finished_lengths: vec![0; n],
        };
        vec_env.reset(base_seed);
        Ok(vec_env)
    }

    /// Restarts every environment: reseeds environment `i`'s stream with
    /// [`env_rng`]`(base_seed, i)`, resets it and zeroes its counters and step results.
    pub fn reset(&mut self, base_seed: u64) {
        let d = self.spec.obs_dim;
        for (index, (slot, obs)) in self
            .slots
            .iter_mut()
            .zip(self.obs.chunks_mut(d))
            .enumerate()
        {
            slot.rng = env_rng(base_seed, index);
            obs.copy_from_slice(slot.env.reset_with_rng(&mut slot.rng));
            slot.episode_return = 0.0;
            slot.episode_length = 0;
        }
        self.final_obs.fill(0.0);
        self.rewards.fill(0.0);
        self.terminated.fill(false);
        self.truncated.fill(false);
        self.finished_returns.fill(0.0);
        self.finished_lengths.fill(0);
        self.copy_counters();
    }

    /// Steps every environment with its row of `actions` (`num_envs * act_dim` values, row
    /// major). The whole batch is checked first: on an error nothing has moved.
    pub fn step(&mut self, actions: &[f64]) -> Result<(), EnvError> {
        let (n, a, d) = (self.slots.len(), self.spec.act_dim, self.spec.obs_dim);
        if actions.len() != n * a {
            return Err(EnvError::Length {
                what: "batch of actions",
                expected: n * a,
                got: actions.len(),
            });
        }
        for (env, action) in actions.chunks(a).enumerate() {
            check_finite("action", action, a).map_err(|source| EnvError::InEnv {
                env,
                source: Box::new(source),
            })?;
        }

        let Self {
            slots,
            pool,
            obs,
            final_obs,
            rewards,
            terminated,
            truncated,
            ..
        } = self;
        let rows = |((((slot, obs), final_obs), action), (reward, (term, trunc))): Row<'_>| {
            step_slot(slot, obs, final_obs, action, reward, term, trunc)
        };
        match pool {
            Some(pool) => pool.install(|| {
                slots
                    .par_iter_mut()
                    .zip(obs.par_chunks_mut(d))
                    .zip(final_obs.par_chunks_mut(d))
                    .zip(actions.par_chunks(a))
                    .zip(
                        rewards
                            .par_iter_mut()
                            .zip(terminated.par_iter_mut().zip(truncated.par_iter_mut())),
                    )
                    .for_each(rows)
            }),
            // One thread: step on the caller; a pool would only add a hand-off per step.
            None => slots
                .iter_mut()
                .zip(obs.chunks_mut(d))
                .zip(final_obs.chunks_mut(d))
                .zip(actions.chunks(a))
                .zip(
                    rewards
                        .iter_mut()
                        .zip(terminated.iter_mut().zip(truncated.iter_mut())),
                )
                .for_each(rows),
        }
        self.copy_counters();
        Ok(())
    }

    /// Moves the per-slot episode counters into the public buffers, closing finished episodes.
    fn copy_counters(&mut self) {
        for (i, slot) in self.slots.iter_mut().enumerate() {
            if self.terminated[i] || self.truncated[i] {
                self.finished_returns[i] = slot.episode_return;
                self.finished_lengths[i] = slot.episode_length;
                slot.episode_return = 0.0;
                slot.episode_length = 0;
            }
            self.episode_returns[i] = slot.episode_return;
            self.episode_lengths[i] = slot.episode_length;
        }
    }

    /// The task's spec (all environments share it).
    pub fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    /// Number of environments.
    pub fn num_envs(&self) -> usize {
        self.slots.len()
    }

    /// Number of threads stepping the environments.
    pub fn threads(&self) -> usize {
        self.threads
    }

    /// Environment `index`, read-only (its state, spec and current observation).
    pub fn env(&self, index: usize) -> &Env {
        &self.slots[index].env
    }

    /// The observations to act on, `num_envs * obs_dim`: after an episode ended, the first
    /// observation of the next one.
    pub fn obs(&self) -> &[f64] {
        &self.obs
    }

    /// The last observation of the episode each environment finished on the last step,
    /// `num_envs * obs_dim`. Only the rows where `terminated || truncated` are from that step;
    /// the others hold older values.
    pub fn final_obs(&self) -> &[f64] {
        &self.final_obs
    }

    /// Rewards of the last step.
    pub fn rewards(&self) -> &[f64] {
        &self.rewards
    }

    /// Terminated flags of the last step.
    pub fn terminated(&self) -> &[bool] {
        &self.terminated
    }

    /// Truncated flags of the last step.
    pub fn truncated(&self) -> &[bool] {
        &self.truncated
    }

    /// Undiscounted return of each environment's current episode so far (zero right after a
    /// reset).
    pub fn episode_returns(&self) -> &[f64] {
        &self.episode_returns
    }

    /// Steps of each environment's current episode so far.
    pub fn episode_lengths(&self) -> &[usize] {
        &self.episode_lengths
    }

    /// Return of the episode each environment finished on the last step; valid where
    /// `terminated || truncated`.
    pub fn finished_returns(&self) -> &[f64] {
        &self.finished_returns
    }

    /// Length of the episode each environment finished on the last step; valid where
    /// `terminated || truncated`.
    pub fn finished_lengths(&self) -> &[usize] {
        &self.finished_lengths
    }
}

impl std::fmt::Debug for VecEnv {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("VecEnv")
            .field("id", &self.spec.id)
            .field("num_envs", &self.slots.len())
            .field("threads", &self.threads())
            .finish_non_exhaustive()
    }
}

#[cfg(test)]
mod tests {
    use rand::Rng;

    use super::*;

    #[test]
    fn stream_zero_is_the_plain_seed() {
        let mut a = env_rng(7, 0);
        let mut b = ChaCha8Rng::seed_from_u64(7);
        assert_eq!(a.random::<u64>(), b.random::<u64>());
    }

    #[test]
    fn streams_of_one_seed_differ() {
        let mut a = env_rng(7, 0);
        let mut b = env_rng(7, 1);
        assert_ne!(a.random::<u64>(), b.random::<u64>());
    }
}
