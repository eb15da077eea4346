//! Bit-for-bit parity with Gymnasium 1.4.0 + mujoco 3.17.0.
//!
//! `scripts/setup.sh` records the traces with `scripts/parity/record.py` into `.deps/parity`
//! (or set `MSCV_PARITY_DIR`). Each `parity_<case>` test replays a trace: every episode starts
//! from the recorded reset state (`reset_to_state`, as Gymnasium's `set_state` after
//! `mj_resetData`) and steps the recorded float64 actions; every observation entry, reward,
//! `info` value and flag must have the same bits as Gymnasium's. The `parity_reset_noise_*`
//! tests check that our reset noise has the distribution Gymnasium's has, against the
//! distribution its source describes and against samples of Gymnasium's resets.

use std::collections::BTreeMap;
use std::path::PathBuf;

use mscv_envs::numpy::{NormRounding, set_norm_rounding};
use mscv_envs::{EnvBuilder, EnvError, EnvId};
use serde::Deserialize;

#[derive(Deserialize)]
struct Trace {
    format: u32,
    env_id: String,
    versions: BTreeMap<String, String>,
    max_episode_steps: usize,
    episodes: Vec<Episode>,
}

#[derive(Deserialize)]
struct Episode {
    seed: u64,
    reset: ResetState,
    actions: Vec<Vec<f64>>,
    obs: Vec<Vec<f64>>,
    reward: Vec<f64>,
    terminated: Vec<bool>,
    truncated: Vec<bool>,
    info: BTreeMap<String, Vec<f64>>,
}

#[derive(Deserialize)]
struct ResetState {
    qpos: Vec<f64>,
    qvel: Vec<f64>,
    obs: Vec<f64>,
}

#[derive(Deserialize)]
struct Resets {
    tasks: BTreeMap<String, ResetSamples>,
}

#[derive(Deserialize)]
struct ResetSamples {
    init_qpos: Vec<f64>,
    init_qvel: Vec<f64>,
    qpos: Vec<Vec<f64>>,
    qvel: Vec<Vec<f64>>,
}

const FORMAT: u32 = 1;

fn parity_dir() -> PathBuf {
    match std::env::var_os("MSCV_PARITY_DIR") {
        Some(dir) => dir.into(),
        None => PathBuf::from(env!("MSCV_DEPS_DIR")).join("parity"),
    }
}

/// Reads a trace file; a missing one fails with what to run, it never skips.
fn read<T: for<'de> Deserialize<'de>>(file: &str) -> T {
    let path = parity_dir().join(file);
    let text = std::fs::read_to_string(&path).unwrap_or_else(|err| {
        panic!(
            "parity trace {} is missing ({err}): run scripts/setup.sh to record the traces from \
             Gymnasium (or set MSCV_PARITY_DIR)",
            path.display()
        )
    });
    serde_json::from_str(&text)
        .unwrap_or_else(|err| panic!("parity trace {} is malformed: {err}", path.display()))
}

/// What a replay covered.
#[derive(Debug, Default)]
struct Coverage {
    episodes: usize,
    steps: usize,
    terminated: usize,
    truncated: usize,
    both: usize,
    out_of_range_actions: usize,
}

fn same(what: &str, ours: f64, theirs: f64) -> Result<(), String> {
    if ours.to_bits() == theirs.to_bits() {
        Ok(())
    } else {
        Err(format!(
            "{what}: ours {ours:e} ({:#018x}) vs gymnasium {theirs:e} ({:#018x}), diff {:e}",
            ours.to_bits(),
            theirs.to_bits(),
            ours - theirs
        ))
    }
}

fn same_vec(what: &str, ours: &[f64], theirs: &[f64]) -> Result<(), String> {
    if ours.len() != theirs.len() {
        return Err(format!(
            "{what}: length {} vs gymnasium {}",
            ours.len(),
            theirs.len()
        ));
    }
    for (i, (&o, &t)) in ours.iter().zip(theirs).enumerate() {
        same(&format!("{what}[{i}]"), o, t)?;
    }
    Ok(())
}

/// Replays the trace `case` and fails on the first difference, naming episode, step and entry.
fn replay(case: &str) -> Coverage {
    let trace: Trace = read(&format!("{case}.json"));
    assert_eq!(
        trace.format, FORMAT,
        "trace format changed: rerun scripts/setup.sh"
    );
    for (package, version) in [("gymnasium", "1.4.0"), ("mujoco", "3.17.0")] {
        assert_eq!(
            trace.versions.get(package).map(String::as_str),
            Some(version),
            "{case}.json was recorded with another {package}: rerun scripts/setup.sh"
        );
    }
    // how the recording machine's numpy rounded np.linalg.norm (its BLAS kernel depends on the
    // CPU); traces from before the probe existed were all recorded with the fused kernel
    let rounding = trace
        .versions
        .get("numpy_norm")
        .map_or(Ok(NormRounding::Fused), |s| s.parse())
        .unwrap_or_else(|e| {
            panic!("{case}.json: {e}: this numpy rounds np.linalg.norm in a way not mirrored")
        });
    set_norm_rounding(rounding);
    let id: EnvId = trace.env_id.parse().expect("trace of a known task");
    let mut env = EnvBuilder::new(id)
        .max_episode_steps(trace.max_episode_steps)
        .build()
        .expect("the model files are set up");
    let spec = env.spec().clone();
    let mut coverage = Coverage::default();

    for (e, episode) in trace.episodes.iter().enumerate() {
        let at = |step: &str| {
            format!(
                "{id} ({case}.json) episode {e} (seed {}) {step}",
                episode.seed
            )
        };
        let obs = env
            .reset_to_state(&episode.reset.qpos, &episode.reset.qvel)
            .expect("recorded state fits the model");
        if let Err(msg) = same_vec("reset obs", obs, &episode.reset.obs) {
            panic!("{}: {msg}", at("reset"));
        }

        let steps = episode.actions.len();
        for t in 0..steps {
            let action = &episode.actions[t];
            let outcome = env
                .step(action)
                .unwrap_or_else(|err| panic!("{}: {err}", at(&format!("step {t}"))));
            let check = || -> Result<(), String> {
                same_vec("obs", env.obs(), &episode.obs[t])?;
                same("reward", outcome.reward, episode.reward[t])?;
                for (name, value) in outcome.terms.iter().chain(outcome.info.iter()) {
                    let theirs = episode
                        .info
                        .get(name)
                        .ok_or_else(|| format!("info['{name}'] is not in gymnasium's info"))?;
                    same(&format!("info['{name}']"), value, theirs[t])?;
                }
                let ours = outcome.terms.len() + outcome.info.len();
                if ours != episode.info.len() {
                    return Err(format!(
                        "info has {ours} entries, gymnasium's has {}: {:?}",
                        episode.info.len(),
                        episode.info.keys().collect::<Vec<_>>()
                    ));
                }
                if (outcome.terminated, outcome.truncated)
                    != (episode.terminated[t], episode.truncated[t])
                {
                    return Err(format!(
                        "(terminated, truncated): ours {:?} vs gymnasium {:?}",
                        (outcome.terminated, outcome.truncated),
                        (episode.terminated[t], episode.truncated[t])
                    ));
                }
                Ok(())
            };
            if let Err(msg) = check() {
                panic!("{}: {msg}", at(&format!("step {t} of {steps}")));
            }
            coverage.out_of_range_actions += action
                .iter()
                .zip(spec.action_low.iter().zip(&spec.action_high))
                .filter(|(a, (lo, hi))| a < lo || a > hi)
                .count();
        }

        // The recorder stops at the end of each episode; so must we.
        let (terminated, truncated) = (episode.terminated[steps - 1], episode.truncated[steps - 1]);
        assert!(
            terminated || truncated,
            "{}: trace episode does not end",
            at("end")
        );
        assert!(
            !env.is_running(),
            "{}: env still running after the episode ended",
            at("end")
        );
        assert!(matches!(
            env.step(&episode.actions[0]),
            Err(EnvError::NeedsReset)
        ));
        coverage.episodes += 1;
        coverage.steps += steps;
        coverage.terminated += terminated as usize;
        coverage.truncated += truncated as usize;
        coverage.both += (terminated && truncated) as usize;
    }
    eprintln!("{case}: bit-exact over {coverage:?}");
    coverage
}

#[test]
fn parity_hopper_terminations_with_out_of_range_actions() {
    let c = replay("hopper");
    assert!(c.terminated >= 3 && c.out_of_range_actions > 0, "{c:?}");
}

#[test]
fn parity_hopper_truncated_by_a_shorter_time_limit() {
    let c = replay("hopper_limit100");
    assert!(
        c.truncated == c.episodes && c.terminated == 0 && c.steps == 200,
        "{c:?}"
    );
}

#[test]
fn parity_hopper_terminated_and_truncated_on_the_same_step() {
    let c = replay("hopper_coincident");
    assert_eq!(c.both, 1, "{c:?}");
}

#[test]
fn parity_walker2d_terminations() {
    let c = replay("walker2d");
    assert!(c.terminated >= 3 && c.out_of_range_actions > 0, "{c:?}");
}

#[test]
fn parity_swimmer_full_episodes() {
    let c = replay("swimmer");
    assert!(c.truncated == c.episodes && c.steps >= 2000, "{c:?}");
}

#[test]
fn parity_reacher_full_episodes() {
    let c = replay("reacher");
    assert!(c.truncated == c.episodes && c.episodes >= 5, "{c:?}");
}

#[test]
fn parity_half_cheetah_full_episodes() {
    let c = replay("half_cheetah");
    assert!(c.truncated == c.episodes && c.steps >= 2000, "{c:?}");
}

#[test]
fn parity_ant_terminations_and_a_full_episode() {
    let c = replay("ant");
    assert!(c.terminated >= 3 && c.truncated >= 1, "{c:?}");
}

// ---- reset noise ----

/// The distribution of one coordinate's reset value around its initial value, from the task's
/// `reset_model`.
#[derive(Clone, Copy, Debug)]
enum Noise {
    /// `uniform(-h, h)`.
    Uniform(f64),
    /// `h * standard_normal()`.
    Normal(f64),
    /// Reacher's goal: uniform in the disk of radius 0.2 (two coordinates), replacing the
    /// initial value rather than added to it.
    Disk,
    /// Exactly the initial value.
    Zero,
}

/// Per coordinate: (qpos noise, qvel noise), from `gymnasium/envs/mujoco/*_v5.py`.
fn reset_noise(id: EnvId, nq: usize, nv: usize) -> (Vec<Noise>, Vec<Noise>) {
    use Noise::*;
    match id {
        EnvId::Hopper | EnvId::Walker2d => (vec![Uniform(5e-3); nq], vec![Uniform(5e-3); nv]),
        EnvId::Swimmer => (vec![Uniform(0.1); nq], vec![Uniform(0.1); nv]),
        EnvId::HalfCheetah | EnvId::Ant => (vec![Uniform(0.1); nq], vec![Normal(0.1); nv]),
        EnvId::Reacher => (
            vec![Uniform(0.1), Uniform(0.1), Disk, Disk],
            vec![Uniform(5e-3), Uniform(5e-3), Zero, Zero],
        ),
    }
}

/// Checks `samples[k][i] - init[i]` against `noise[i]` for every coordinate `i`.
fn check_noise(who: &str, samples: &[Vec<f64>], init: &[f64], noise: &[Noise]) {
    let n = samples.len() as f64;
    let base = |i: usize| {
        if matches!(noise[i], Noise::Disk) {
            0.0
        } else {
            init[i]
        }
    };
    for (i, kind) in noise.iter().enumerate() {
        let x: Vec<f64> = samples.iter().map(|s| s[i] - base(i)).collect();
        let mean = x.iter().sum::<f64>() / n;
        let std = (x.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n).sqrt();
        let (min, max) = x
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &v| {
                (lo.min(v), hi.max(v))
            });
        let at = format!(
            "{who} coordinate {i} ({kind:?}): mean {mean:e} std {std:e} range [{min:e}, {max:e}]"
        );
        match *kind {
            Noise::Uniform(h) => {
                // in [-h, h) up to the rounding of init + noise
                let slack = 1e-12;
                assert!(min >= -h - slack && max < h + slack, "{at}");
                assert!(
                    min < -0.9 * h && max > 0.9 * h,
                    "{at}: does not fill the range"
                );
                assert!(mean.abs() < 5.0 * h / 3f64.sqrt() / n.sqrt(), "{at}");
                assert!((std / (h / 3f64.sqrt()) - 1.0).abs() < 0.2, "{at}");
            }
            Noise::Normal(s) => {
                assert!(mean.abs() < 5.0 * s / n.sqrt(), "{at}");
                assert!((std / s - 1.0).abs() < 0.2, "{at}");
            }
            Noise::Disk => {
                assert!(
                    min > -0.2 && max < 0.2 && mean.abs() < 5.0 * 0.1 / n.sqrt(),
                    "{at}"
                );
            }
            Noise::Zero => assert!(min == 0.0 && max == 0.0, "{at}"),
        }
    }
    // The disk coordinates come in pairs: inside radius 0.2, with E[r^2] = 0.2^2 / 2.
    let disk: Vec<usize> = (0..noise.len())
        .filter(|&i| matches!(noise[i], Noise::Disk))
        .collect();
    if let [a, b] = disk[..] {
        let r2: Vec<f64> = samples
            .iter()
            .map(|s| s[a].powi(2) + s[b].powi(2))
            .collect();
        assert!(r2.iter().all(|&r| r < 0.04), "{who}: goal outside the disk");
        let mean_r2 = r2.iter().sum::<f64>() / n;
        // Var[r^2] = R^4 / 12 for the uniform disk
        assert!(
            (mean_r2 - 0.02).abs() < 5.0 * (0.04 / 12f64.sqrt()) / n.sqrt(),
            "{who}: mean r^2 {mean_r2}"
        );
    }
}

fn check_reset_noise(id: EnvId) {
    let resets: Resets = read("resets.json");
    let gym = resets
        .tasks
        .get(id.name())
        .unwrap_or_else(|| panic!("resets.json has no {id}: rerun scripts/setup.sh"));
    let mut env = EnvBuilder::new(id)
        .build()
        .expect("the model files are set up");
    let (nq, nv) = (env.qpos().len(), env.qvel().len());
    let (qpos_noise, qvel_noise) = reset_noise(id, nq, nv);

    // Gymnasium's initial state is ours.
    env.reset_to_state(&gym.init_qpos, &gym.init_qvel).unwrap();
    let init_qpos = env.model().ffi().qpos0;
    let init_qpos = unsafe { std::slice::from_raw_parts(init_qpos, nq) }.to_vec();
    assert_eq!(init_qpos, gym.init_qpos, "{id}: init_qpos");
    assert!(gym.init_qvel.iter().all(|&v| v == 0.0), "{id}: init_qvel");

    // Gymnasium's samples follow the distribution we read from its source ...
    check_noise(
        &format!("{id} gymnasium qpos"),
        &gym.qpos,
        &init_qpos,
        &qpos_noise,
    );
    check_noise(
        &format!("{id} gymnasium qvel"),
        &gym.qvel,
        &gym.init_qvel,
        &qvel_noise,
    );

    // ... and so do ours.
    let (mut qpos, mut qvel) = (Vec::new(), Vec::new());
    for k in 0..3000 {
        env.reset(if k == 0 { Some(99) } else { None });
        qpos.push(env.qpos().to_vec());
        qvel.push(env.qvel().to_vec());
    }
    check_noise(&format!("{id} ours qpos"), &qpos, &init_qpos, &qpos_noise);
    check_noise(
        &format!("{id} ours qvel"),
        &qvel,
        &gym.init_qvel,
        &qvel_noise,
    );

    // Reproducible per seed.
    let first = env.reset(Some(5)).to_vec();
    env.reset(None);
    assert_eq!(
        env.reset(Some(5)),
        &first[..],
        "{id}: same seed, same reset"
    );
    assert_ne!(
        env.reset(Some(6)),
        &first[..],
        "{id}: other seed, other reset"
    );
}

#[test]
fn parity_reset_noise_hopper() {
    check_reset_noise(EnvId::Hopper);
}

#[test]
fn parity_reset_noise_walker2d() {
    check_reset_noise(EnvId::Walker2d);
}

#[test]
fn parity_reset_noise_swimmer() {
    check_reset_noise(EnvId::Swimmer);
}

#[test]
fn parity_reset_noise_reacher() {
    check_reset_noise(EnvId::Reacher);
}

#[test]
fn parity_reset_noise_half_cheetah() {
    check_reset_noise(EnvId::HalfCheetah);
}

#[test]
fn parity_reset_noise_ant() {
    check_reset_noise(EnvId::Ant);
}
