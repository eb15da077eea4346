//! The task's own simulator as MSCV's model (`algorithm.mscv.model = "exact"`): a perfect
//! model, to measure what the control variate could buy with no model error.

use std::sync::Mutex;

use mscv_algo::AlgoError;
use mscv_algo::exact::ExactModel;
use mscv_envs::{Env, EnvBuilder, EnvError, EnvId};

/// Real environments stepped from the states imagined observations stand for
/// ([`Env::reset_to_obs`]); the rows of one call are spread over one environment per thread.
pub struct Simulator {
    id: EnvId,
    envs: Vec<Mutex<Env>>,
}

impl std::fmt::Debug for Simulator {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Simulator")
            .field("env", &self.id.name())
            .field("threads", &self.envs.len())
            .finish()
    }
}

impl Simulator {
    /// `threads` environments of the builder's task; refused for a task whose next step its
    /// observation does not determine (Ant).
    pub fn new(builder: &EnvBuilder, threads: usize) -> Result<Self, EnvError> {
        let model = builder.load_model()?;
        let envs = (0..threads.max(1))
            .map(|_| {
                let mut env = builder.build_with_model(model.clone())?;
                let obs = env.reset(Some(0)).to_vec();
                env.reset_to_obs(&obs)?;
                Ok(Mutex::new(env))
            })
            .collect::<Result<Vec<_>, EnvError>>()?;
        Ok(Simulator {
            id: builder.id(),
            envs,
        })
    }
}

fn step_rows(
    env: &mut Env,
    s: &[f64],
    a: &[f64],
    next: &mut [f64],
    r: &mut [f64],
) -> Result<(), EnvError> {
    let (n, m) = (env.spec().obs_dim, env.spec().act_dim);
    for (i, rr) in r.iter_mut().enumerate() {
        env.reset_to_obs(&s[i * n..(i + 1) * n])?;
        *rr = env.step(&a[i * m..(i + 1) * m])?.reward;
        next[i * n..(i + 1) * n].copy_from_slice(env.obs());
    }
    Ok(())
}

impl ExactModel for Simulator {
    fn obs_dim(&self) -> usize {
        self.id.obs_dim()
    }

    fn act_dim(&self) -> usize {
        self.id.act_dim()
    }

    fn step(&self, s: &[f64], a: &[f64]) -> mscv_algo::Result<(Vec<f64>, Vec<f64>)> {
        let (n, m) = (self.obs_dim(), self.act_dim());
        let rows = s.len() / n;
        let (mut next, mut reward) = (vec![0.0; rows * n], vec![0.0; rows]);
        let per = rows.div_ceil(self.envs.len()).max(1);
        let results: Vec<Result<(), EnvError>> = std::thread::scope(|scope| {
            let handles: Vec<_> = next
                .chunks_mut(per * n)
                .zip(reward.chunks_mut(per))
                .zip(s.chunks(per * n).zip(a.chunks(per * m)))
                .zip(&self.envs)
                .map(|(((next, r), (s, a)), env)| {
                    scope.spawn(move || {
                        let mut env = env.lock().unwrap_or_else(|p| p.into_inner());
                        step_rows(&mut env, s, a, next, r)
                    })
                })
                .collect();
            handles
                .into_iter()
                .map(|h| h.join().expect("a simulator thread panicked"))
                .collect()
        });
        for r in results {
            r.map_err(|e| AlgoError::Simulator(e.to_string()))?;
        }
        Ok((next, reward))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_simulator_steps_rows_as_the_environment_does_and_refuses_ant() {
        let builder = EnvBuilder::new(EnvId::Hopper);
        let sim = Simulator::new(&builder, 2).unwrap();
        let mut env = builder.build().unwrap();
        let (mut s, mut a, mut want_s, mut want_r) = (vec![], vec![], vec![], vec![]);
        env.reset(Some(3));
        for t in 0..5 {
            let action = [0.1 * t as f64, -0.2, 0.3];
            s.extend_from_slice(env.obs());
            a.extend_from_slice(&action);
            want_r.push(env.step(&action).unwrap().reward);
            want_s.extend_from_slice(env.obs());
        }
        let (got_s, got_r) = sim.step(&s, &a).unwrap();
        let err = got_s
            .iter()
            .zip(&want_s)
            .chain(got_r.iter().zip(&want_r))
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f64::max);
        assert!(err < 1e-9, "{err}");
        let e = Simulator::new(&EnvBuilder::new(EnvId::Ant), 1).unwrap_err();
        assert!(e.to_string().contains("Ant-v5"), "{e}");
    }
}
