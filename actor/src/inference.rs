//! The real acting policy: [`mscv_algo::policy::PolicyInference`], the candle-free forward pass
//! of a policy snapshot, driven row by row.

use mscv_algo::policy::PolicyInference;
use rand_chacha::ChaCha8Rng;

use crate::worker::ActingPolicy;

impl ActingPolicy for PolicyInference {
    fn version(&self) -> u64 {
        PolicyInference::version(self)
    }

    /// One `sample` per row; the rows are as many as `logp` has entries.
    fn act(
        &mut self,
        obs: &[f32],
        rng: &mut ChaCha8Rng,
        actions: &mut [f32],
        noise: &mut [f32],
        logp: &mut [f32],
    ) {
        let (n, m) = (self.obs_dim(), self.act_dim());
        let rows = obs
            .chunks_exact(n)
            .zip(actions.chunks_exact_mut(m))
            .zip(noise.chunks_exact_mut(m));
        for (((o, a), e), lp) in rows.zip(logp.iter_mut()) {
            *lp = self.sample(o, rng, a, e);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::DType;
    use mscv_algo::config::PolicyConfig;
    use mscv_algo::policy::GaussianPolicy;
    use rand::SeedableRng;

    #[test]
    fn acting_matches_sampling_row_by_row_with_the_same_noise_stream() {
        let mut init = ChaCha8Rng::seed_from_u64(1);
        let cfg = PolicyConfig {
            output_gain: 1.0,
            ..Default::default()
        };
        let snapshot = GaussianPolicy::new(&cfg, 4, 2, DType::F32, &mut init)
            .unwrap()
            .snapshot(7)
            .unwrap();
        let mut p = PolicyInference::new(&snapshot).unwrap();
        let obs: Vec<f32> = (0..12).map(|i| i as f32 * 0.1 - 0.5).collect();
        let (mut a, mut e, mut lp) = (vec![0.0; 6], vec![0.0; 6], vec![0.0; 3]);
        ActingPolicy::act(
            &mut p,
            &obs,
            &mut ChaCha8Rng::seed_from_u64(9),
            &mut a,
            &mut e,
            &mut lp,
        );
        assert_eq!(ActingPolicy::version(&p), 7);
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        for r in 0..3 {
            let (mut a1, mut e1) = ([0.0; 2], [0.0; 2]);
            let l = p.sample(&obs[r * 4..(r + 1) * 4], &mut rng, &mut a1, &mut e1);
            assert_eq!(
                (&a[r * 2..(r + 1) * 2], &e[r * 2..(r + 1) * 2]),
                (&a1[..], &e1[..])
            );
            assert_eq!(lp[r], l);
            assert!((p.log_prob(&obs[r * 4..(r + 1) * 4], &a1) - l).abs() < 1e-4);
        }
    }
}
