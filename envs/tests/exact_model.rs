//! The environment as its own exact model: stepped from a state rebuilt from an observation
//! alone, it gives the next observation and reward the original episode gave.

use mscv_envs::{EnvId, make};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

#[test]
fn a_state_rebuilt_from_its_observation_steps_as_the_original_did() {
    for id in EnvId::ALL.into_iter().filter(|&id| id != EnvId::Ant) {
        let mut env = make(id.name()).unwrap();
        let mut twin = make(id.name()).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        env.reset(Some(7));
        let m = env.spec().act_dim;
        let mut worst = (0.0f64, 0.0f64);
        let (mut steps, mut compared) = (0, 0);
        while steps < 60 {
            let action: Vec<f64> = (0..m).map(|_| rng.random_range(-0.3..0.3)).collect();
            let obs = env.obs().to_vec();
            // Hopper and Walker2d observe their velocities clipped at +-10: a state at the
            // clip is not what its observation says
            let clipped = obs.iter().any(|v| v.abs() == 10.0);
            twin.reset_to_obs(&obs).unwrap();
            let real = env.step(&action).unwrap();
            let imagined = twin.step(&action).unwrap();
            let de = env
                .obs()
                .iter()
                .zip(twin.obs())
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max);
            if !clipped {
                worst = (
                    worst.0.max(de),
                    worst.1.max((real.reward - imagined.reward).abs()),
                );
                assert_eq!(real.terminated, imagined.terminated, "{id:?} step {steps}");
                compared += 1;
            }
            steps += 1;
            if real.done() {
                env.reset(Some(7 + steps as u64));
            }
        }
        // x (and y) are not observed and enter only as differences; Reacher's angles come
        // back through atan2: both cost rounding, nothing more
        assert!(worst.0 < 1e-9 && worst.1 < 1e-9, "{id:?}: {worst:?}");
        assert!(compared >= 30, "{id:?}: only {compared} unclipped steps");
    }
}

#[test]
fn an_observation_of_the_wrong_size_or_with_a_nan_is_refused() {
    let mut env = make("Hopper-v5").unwrap();
    env.reset(Some(1));
    assert!(env.reset_to_obs(&[0.0; 3]).is_err());
    let mut obs = env.obs().to_vec();
    obs[2] = f64::NAN;
    assert!(env.reset_to_obs(&obs).is_err());
    let mut ant = make("Ant-v5").unwrap();
    let obs = ant.reset(Some(1)).to_vec();
    let e = ant.reset_to_obs(&obs).unwrap_err().to_string();
    assert!(
        e.contains("Ant-v5") && e.contains("more than its observation"),
        "{e}"
    );
}
