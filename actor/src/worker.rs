//! The rollout worker: a [`VecEnv`] stepped with the current policy, its steps cut into
//! [`Segment`]s. Both wirings use it: the in-process trainer calls it on a thread, the actor
//! process in its main loop.

use mscv_envs::{EnvBuilder, VecEnv};
use mscv_types::Segment;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::ActorError;
use crate::segments::SegmentBuilder;

/// What the worker needs from a policy. `algo::PolicyInference` is the real one; tests may use
/// anything that samples a Gaussian.
pub trait ActingPolicy {
    /// The policy version, recorded in every segment it acts in.
    fn version(&self) -> u64;
    /// For each row of `obs` (raw observations, `rows * obs_dim`), samples eps ~ N(0, I) from
    /// `rng` and writes a = mu(s) + exp(log_std) eps, eps and log pi(a|s).
    fn act(
        &mut self,
        obs: &[f32],
        rng: &mut ChaCha8Rng,
        actions: &mut [f32],
        noise: &mut [f32],
        logp: &mut [f32],
    );
}

pub struct RolloutWorker {
    envs: VecEnv,
    builders: Vec<SegmentBuilder>,
    rng: ChaCha8Rng,
    obs: Vec<f32>,
    next_obs: Vec<f32>,
    actions: Vec<f32>,
    actions_f64: Vec<f64>,
    noise: Vec<f32>,
    logp: Vec<f32>,
    steps: u64,
}

/// Seeds of the environments' reset streams and of the policy noise, kept apart so that
/// changing the number of environments does not shift one onto the other.
fn noise_seed(seed: u64, actor_id: u32) -> u64 {
    seed ^ 0x9e37_79b9_7f4a_7c15u64.wrapping_mul(actor_id as u64 + 1)
}

impl RolloutWorker {
    /// `num_envs` environments of `builder` on `threads` threads, reset from `seed`; segments at
    /// most `max_segment_len` steps long.
    pub fn new(
        builder: &EnvBuilder,
        num_envs: usize,
        threads: usize,
        seed: u64,
        actor_id: u32,
        max_segment_len: usize,
    ) -> Result<Self, ActorError> {
        let env_seed = seed.wrapping_add((actor_id as u64) << 32);
        let envs = VecEnv::new(builder, num_envs, threads, env_seed)?;
        let (n, m) = (envs.spec().obs_dim, envs.spec().act_dim);
        let builders = (0..num_envs)
            .map(|i| SegmentBuilder::new(actor_id, i as u32, n, m, max_segment_len))
            .collect();
        let mut w = RolloutWorker {
            envs,
            builders,
            rng: ChaCha8Rng::seed_from_u64(noise_seed(seed, actor_id)),
            obs: vec![0.0; num_envs * n],
            next_obs: vec![0.0; num_envs * n],
            actions: vec![0.0; num_envs * m],
            actions_f64: vec![0.0; num_envs * m],
            noise: vec![0.0; num_envs * m],
            logp: vec![0.0; num_envs],
            steps: 0,
        };
        w.load_obs();
        Ok(w)
    }

    fn load_obs(&mut self) {
        for (o, &x) in self.obs.iter_mut().zip(self.envs.obs()) {
            *o = x as f32;
        }
    }

    pub fn num_envs(&self) -> usize {
        self.envs.num_envs()
    }

    pub fn envs(&self) -> &VecEnv {
        &self.envs
    }

    /// Environment steps taken so far (all environments together).
    pub fn total_steps(&self) -> u64 {
        self.steps
    }

    /// Steps every environment once with `policy`; closed segments go to `sink`.
    pub fn step(
        &mut self,
        policy: &mut dyn ActingPolicy,
        sink: &mut dyn FnMut(Segment),
    ) -> Result<(), ActorError> {
        let spec = self.envs.spec();
        let (n, m) = (spec.obs_dim, spec.act_dim);
        policy.act(
            &self.obs,
            &mut self.rng,
            &mut self.actions,
            &mut self.noise,
            &mut self.logp,
        );
        if let Some(i) = self.actions.iter().position(|a| !a.is_finite()) {
            return Err(ActorError::NonFiniteAction { index: i / m });
        }
        for (d, &a) in self.actions_f64.iter_mut().zip(&self.actions) {
            *d = a as f64;
        }
        self.envs.step(&self.actions_f64)?;
        let version = policy.version();
        let (term, trunc) = (self.envs.terminated(), self.envs.truncated());
        for e in 0..self.builders.len() {
            let done = term[e] || trunc[e];
            let src = if done {
                self.envs.final_obs()
            } else {
                self.envs.obs()
            };
            for (o, &x) in self.next_obs[e * n..(e + 1) * n]
                .iter_mut()
                .zip(&src[e * n..(e + 1) * n])
            {
                *o = x as f32;
            }
            let b = &mut self.builders[e];
            if let Some(s) = b.push(
                version,
                &self.obs[e * n..(e + 1) * n],
                &self.noise[e * m..(e + 1) * m],
                &self.actions[e * m..(e + 1) * m],
                self.logp[e],
                self.envs.rewards()[e] as f32,
            ) {
                sink(s);
            }
            if let Some(s) = b.after_step(&self.next_obs[e * n..(e + 1) * n], term[e], trunc[e]) {
                sink(s);
            }
        }
        self.load_obs();
        self.steps += self.builders.len() as u64;
        Ok(())
    }

    /// Closes every open segment where it stands (a batch is complete, or shutdown).
    pub fn flush(&mut self, sink: &mut dyn FnMut(Segment)) {
        let n = self.envs.spec().obs_dim;
        for (e, b) in self.builders.iter_mut().enumerate() {
            if let Some(s) = b.cut(&self.obs[e * n..(e + 1) * n]) {
                sink(s);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mscv_envs::EnvId;
    use rand_distr::{Distribution, StandardNormal};

    /// A zero-mean Gaussian with unit std: enough to drive the environments.
    struct Noise(u64);
    impl ActingPolicy for Noise {
        fn version(&self) -> u64 {
            self.0
        }
        fn act(
            &mut self,
            _: &[f32],
            rng: &mut ChaCha8Rng,
            a: &mut [f32],
            eps: &mut [f32],
            logp: &mut [f32],
        ) {
            for (a, e) in a.iter_mut().zip(eps.iter_mut()) {
                *e = StandardNormal.sample(rng);
                *a = *e;
            }
            logp.fill(-1.0);
        }
    }

    fn collect(envs: usize, steps: usize) -> Vec<Segment> {
        let b = EnvBuilder::new(EnvId::Hopper);
        let mut w = RolloutWorker::new(&b, envs, 2, 7, 0, 64).unwrap();
        let mut out = Vec::new();
        for i in 0..steps {
            let mut p = Noise((i / 50) as u64);
            w.step(&mut p, &mut |s| out.push(s)).unwrap();
        }
        w.flush(&mut |s| out.push(s));
        out
    }

    #[test]
    fn segments_cover_every_step_once_and_are_valid() {
        let segs = collect(3, 120);
        assert_eq!(segs.iter().map(|s| s.len()).sum::<usize>(), 3 * 120);
        for s in &segs {
            s.validate().unwrap();
            assert!(s.len() <= 64);
        }
        // per env, sequence numbers are gapless and steps chain: each segment starts where the
        // previous one's episode left off
        for e in 0..3 {
            let mine: Vec<&Segment> = segs.iter().filter(|s| s.header.env_index == e).collect();
            for (i, s) in mine.iter().enumerate() {
                assert_eq!(s.header.seq, i as u64);
                if i > 0 && !mine[i - 1].header.episode_end() {
                    assert_eq!(mine[i - 1].next_obs, s.obs[..11].to_vec());
                    assert_eq!(s.header.episode, mine[i - 1].header.episode);
                }
            }
        }
        assert!(
            segs.iter().any(|s| s.header.terminated()),
            "random Hopper falls"
        );
    }

    #[test]
    fn the_same_seed_gives_the_same_segments() {
        assert_eq!(collect(2, 60), collect(2, 60));
    }
}
