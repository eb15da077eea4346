//! Throughput measurements behind the `env-bench` binary and `docs/bench-envs.md`.
//!
//! Per task, on one core: the raw physics rate (`mj_step` calls per second on the task's model
//! with random controls, divided by `frame_skip`: the most environment steps a core can do), our
//! [`Env`]'s steps per second with random actions and resets, and
//! `gymnasium.make(id)`'s in the project's Python venv. Then [`VecEnv`] throughput at 1 and 2
//! threads. Each rate is the best of a few rounds, which is the least disturbed by other work on
//! the machine.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Arc;
use std::time::{Duration, Instant};

use mujoco_rs::prelude::{MjData, MjModel};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::{Env, EnvBuilder, EnvError, EnvId, VecEnv};

/// What to measure and for how long.
#[derive(Clone, Debug)]
pub struct BenchOptions {
    /// The tasks, in table order.
    pub tasks: Vec<EnvId>,
    /// Length of one measurement round.
    pub round: Duration,
    /// Rounds per rate; the best is reported.
    pub rounds: usize,
    /// Environments in the [`VecEnv`] measurements.
    pub vec_envs: usize,
    /// The Python with gymnasium and mujoco; `None` skips the Gymnasium column.
    pub python: Option<PathBuf>,
}

impl Default for BenchOptions {
    fn default() -> Self {
        BenchOptions {
            tasks: EnvId::ALL.to_vec(),
            round: Duration::from_secs(1),
            rounds: 3,
            vec_envs: 16,
            python: default_python(),
        }
    }
}

/// The venv `scripts/setup.sh` makes, if it is there.
pub fn default_python() -> Option<PathBuf> {
    let deps = std::env::var_os("MSCV_DEPS_DIR")
        .map(PathBuf::from)
        .or_else(|| option_env!("MSCV_DEPS_DIR").map(PathBuf::from))?;
    let python = deps.join("venv/bin/python");
    python.is_file().then_some(python)
}

/// One task's rates, in environment steps per second unless named otherwise.
#[derive(Clone, Debug)]
pub struct TaskRates {
    /// The task.
    pub id: EnvId,
    /// Raw `mj_step` calls per second, replaying the states and controls of our env's run.
    pub mj_steps: f64,
    /// `mj_steps / frame_skip`: the physics bound for one core.
    pub bound: f64,
    /// Our [`Env`] on one core.
    pub env: f64,
    /// Gymnasium's Python env on one core, or why it was not measured.
    pub gymnasium: Result<f64, String>,
    /// [`VecEnv`] with one thread.
    pub vec_1: f64,
    /// [`VecEnv`] with two threads.
    pub vec_2: f64,
}

/// Runs `f` (which does some work and returns how many steps it took) repeatedly for `round`,
/// `rounds` times after a short warm-up, and returns the best rate.
fn best_rate(round: Duration, rounds: usize, mut f: impl FnMut() -> usize) -> f64 {
    let warm_up = Instant::now();
    while warm_up.elapsed() < round / 4 {
        f();
    }
    (0..rounds.max(1))
        .map(|_| {
            let start = Instant::now();
            let mut steps = 0;
            while start.elapsed() < round {
                steps += f();
            }
            steps as f64 / start.elapsed().as_secs_f64()
        })
        .fold(0.0, f64::max)
}

/// Random actions in the action range, `count` of them back to back, drawn up front so the
/// loops time physics, not random numbers.
fn random_actions(low: &[f64], high: &[f64], count: usize, seed: u64) -> Vec<f64> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let d = low.len();
    (0..count * d)
        .map(|k| low[k % d] + (high[k % d] - low[k % d]) * rng.random::<f64>())
        .collect()
}

const ACTION_BUFFER: usize = 4096;

/// The episodes of one timed run of an [`Env`]: each one's reset state and length, in order.
struct Run {
    episodes: Vec<(Vec<f64>, Vec<f64>, usize)>,
}

/// Steps `env` through `steps` random actions from a seeded reset, resetting whenever an episode
/// ends, and returns the time taken with the episodes it went through.
fn timed_env_run(env: &mut Env, actions: &[f64], steps: usize) -> (Duration, Run) {
    let a = env.spec().act_dim;
    let mut episodes = Vec::with_capacity(steps / 8 + 1);
    env.reset(Some(0));
    episodes.push((env.qpos().to_vec(), env.qvel().to_vec(), 0));
    let start = Instant::now();
    for i in 0..steps {
        let k = i % ACTION_BUFFER;
        let outcome = env
            .step(&actions[k * a..(k + 1) * a])
            .expect("valid action");
        if let Some(current) = episodes.last_mut() {
            current.2 += 1;
        }
        if outcome.done() {
            env.reset(None);
            episodes.push((env.qpos().to_vec(), env.qvel().to_vec(), 0));
        }
    }
    (start.elapsed(), Run { episodes })
}

/// Replays `run`'s trajectory with MuJoCo alone (same reset states, same controls, `frame_skip`
/// `mj_step` calls per action) and returns the time spent in `mj_step`, resets excluded.
fn timed_physics_replay(
    model: &Arc<MjModel>,
    run: &Run,
    actions: &[f64],
    frame_skip: usize,
) -> Duration {
    let mut data = MjData::new(model.clone());
    let a = model.ffi().nu as usize;
    let mut elapsed = Duration::ZERO;
    let mut i = 0;
    for (qpos, qvel, len) in &run.episodes {
        data.reset();
        data.qpos_mut().copy_from_slice(qpos);
        data.qvel_mut().copy_from_slice(qvel);
        data.forward();
        let start = Instant::now();
        for _ in 0..*len {
            let k = i % ACTION_BUFFER;
            data.ctrl_mut()
                .copy_from_slice(&actions[k * a..(k + 1) * a]);
            for _ in 0..frame_skip {
                data.step();
            }
            i += 1;
        }
        elapsed += start.elapsed();
    }
    elapsed
}

/// Measures one task.
pub fn measure_task(id: EnvId, options: &BenchOptions) -> Result<TaskRates, EnvError> {
    let builder = EnvBuilder::new(id);
    let model = builder.load_model()?;
    let mut env = builder.build_with_model(model.clone())?;
    let (low, high) = (
        env.spec().action_low.clone(),
        env.spec().action_high.clone(),
    );
    let a = low.len();
    let actions = random_actions(&low, &high, ACTION_BUFFER, 1);
    let (round, rounds) = (options.round, options.rounds.max(1));

    // Our env and the physics bound on the very same trajectory: a run of the env (random
    // actions, resets at episode ends) and a replay of its states and controls through mj_step
    // alone. Free-running mj_step would visit other states (a fallen Hopper lies in contact with
    // the floor and steps slower), so it would not bound the env's work.
    let probe = timed_env_run(&mut env, &actions, 2000).0;
    let steps = ((round.as_secs_f64() / probe.as_secs_f64() * 2000.0) as usize).max(2000);
    let (mut env_time, mut physics_time) = (Duration::MAX, Duration::MAX);
    let frame_skip = id.frame_skip();
    for _ in 0..rounds {
        let (elapsed, run) = timed_env_run(&mut env, &actions, steps);
        env_time = env_time.min(elapsed);
        physics_time = physics_time.min(timed_physics_replay(&model, &run, &actions, frame_skip));
    }
    let mj_steps = (steps * frame_skip) as f64 / physics_time.as_secs_f64();
    let env_rate = steps as f64 / env_time.as_secs_f64();

    let gymnasium = match &options.python {
        Some(python) => gymnasium_rate(python, id, options),
        None => Err("no Python venv (run scripts/setup.sh)".into()),
    };

    let vec_rate = |threads: usize| -> Result<f64, EnvError> {
        let n = options.vec_envs;
        let mut vec_env = VecEnv::new(&builder, n, threads, 0)?;
        let batches = random_actions(&low, &high, n * 64, 2);
        let mut b = 0;
        Ok(best_rate(round, rounds, || {
            for _ in 0..4 {
                vec_env
                    .step(&batches[b * n * a..(b + 1) * n * a])
                    .expect("valid batch");
                b = (b + 1) % 64;
            }
            4 * n
        }))
    };

    Ok(TaskRates {
        id,
        mj_steps,
        bound: mj_steps / frame_skip as f64,
        env: env_rate,
        gymnasium,
        vec_1: vec_rate(1)?,
        vec_2: vec_rate(2)?,
    })
}

/// Times `gymnasium.make(id)` in a Python child process: random float64 actions in the action
/// range, a reset whenever an episode ends, best of the rounds.
pub fn gymnasium_rate(python: &Path, id: EnvId, options: &BenchOptions) -> Result<f64, String> {
    const SCRIPT: &str = r#"
import sys, time, warnings
import numpy as np, gymnasium as gym
warnings.filterwarnings("ignore")
env_id, seconds, rounds = sys.argv[1], float(sys.argv[2]), int(sys.argv[3])
env = gym.make(env_id)
low = env.action_space.low.astype(np.float64)
high = env.action_space.high.astype(np.float64)
actions = np.random.default_rng(1).uniform(low, high, size=(4096, low.size))
env.reset(seed=0)
i = 0
def run(duration):
    global i
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < duration:
        for _ in range(64):
            _, _, terminated, truncated, _ = env.step(actions[i])
            if terminated or truncated:
                env.reset()
            i = (i + 1) % 4096
        steps += 64
    return steps / (time.perf_counter() - start)
run(seconds / 4)
print(max(run(seconds) for _ in range(rounds)))
"#;
    let output = Command::new(python)
        .args(["-c", SCRIPT, id.name()])
        .arg(options.round.as_secs_f64().to_string())
        .arg(options.rounds.max(1).to_string())
        .output()
        .map_err(|err| format!("could not run {}: {err}", python.display()))?;
    if !output.status.success() {
        let stderr = String::from_utf8_lossy(&output.stderr);
        return Err(format!("gymnasium run failed: {}", stderr.trim()));
    }
    let stdout = String::from_utf8_lossy(&output.stdout);
    let last = stdout.lines().last().unwrap_or_default().trim();
    last.parse()
        .map_err(|_| format!("unexpected gymnasium output: {last}"))
}

/// The machine the numbers come from.
#[derive(Clone, Debug)]
pub struct Machine {
    /// Logical CPUs available to this process.
    pub cpus: usize,
    /// `model name` from `/proc/cpuinfo`.
    pub cpu_model: String,
    /// `/proc/loadavg`'s 1, 5 and 15 minute averages.
    pub load: String,
}

impl Machine {
    /// Reads the machine's description now.
    pub fn describe() -> Machine {
        let cpuinfo = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
        let cpu_model = cpuinfo
            .lines()
            .find_map(|l| l.strip_prefix("model name").and_then(|r| r.split_once(':')))
            .map(|(_, m)| m.trim().to_owned())
            .unwrap_or_else(|| "unknown".into());
        Machine {
            cpus: std::thread::available_parallelism().map_or(1, |n| n.get()),
            cpu_model,
            load: load_average(),
        }
    }
}

/// `/proc/loadavg`'s three averages, or "unknown".
pub fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .ok()
        .map(|l| l.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_else(|| "unknown".into())
}

/// Today's UTC date as `YYYY-MM-DD` (civil-from-days, H. Hinnant's algorithm).
pub fn utc_date() -> String {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let z = (secs / 86_400) as i64 + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!("{year:04}-{month:02}-{day:02}")
}

fn thousands(x: f64) -> String {
    format!("{:.1}k", x / 1000.0)
}

/// The report: a header with the machine, date, load and command, then one table row per task.
pub fn markdown(
    rates: &[TaskRates],
    options: &BenchOptions,
    machine: &Machine,
    load_after: &str,
    command: &str,
) -> String {
    let mut out = String::new();
    out.push_str("# Environment throughput\n\n");
    out.push_str(&format!(
        "Written by `env-bench` on {date}. Command:\n\n```\n{command}\n```\n\n",
        date = utc_date()
    ));
    out.push_str(&format!(
        "- Machine: {} logical CPUs (`nproc`), {}.\n- Load average (1, 5, 15 min) before the run: \
         {}; after: {load_after}.\n- MuJoCo 3.17.0; Gymnasium 1.4.0 from `.deps/venv`; release build.\n\
         - Each rate is the best of {} rounds of {:.1} s after a warm-up; random actions uniform \
         in the action range, a reset whenever an episode ends.\n\n",
        machine.cpus,
        machine.cpu_model,
        machine.load,
        options.rounds,
        options.round.as_secs_f64(),
    ));
    let busy = |load: &str| {
        load.split_whitespace()
            .next()
            .and_then(|l| l.parse::<f64>().ok())
            .is_some_and(|l| l > 0.5)
    };
    if busy(&machine.load) || busy(load_after) {
        out.push_str(
            "**The machine was busy during the run** (1-minute load above 0.5): other processes \
             took CPU time, so the rates, and most of all the two-thread scaling, are lower than on \
             a quiet machine.\n\n",
        );
    }
    let n = options.vec_envs;
    out.push_str(&format!(
        "| Task | mj_step/s | bound (env steps/s) | ours, 1 core | ours / bound | Gymnasium, 1 core | ours / Gymnasium | VecEnv {n} envs, 1 thread | 2 threads | 2 / 1 threads |\n"
    ));
    out.push_str("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n");
    for r in rates {
        let (gym, ratio) = match &r.gymnasium {
            Ok(g) => (thousands(*g), format!("{:.2}x", r.env / g)),
            Err(_) => ("n/a".into(), "n/a".into()),
        };
        out.push_str(&format!(
            "| {} | {} | {} | {} | {:.3} | {} | {} | {} | {} | {:.2}x |\n",
            r.id,
            thousands(r.mj_steps),
            thousands(r.bound),
            thousands(r.env),
            r.env / r.bound,
            gym,
            ratio,
            thousands(r.vec_1),
            thousands(r.vec_2),
            r.vec_2 / r.vec_1,
        ));
    }
    for r in rates {
        if let Err(why) = &r.gymnasium {
            out.push_str(&format!("\n{}: Gymnasium not measured: {why}\n", r.id));
        }
    }
    out.push_str(&format!(
        "\n## Reading the table\n\n\
         - **bound**: `mj_step` alone, replaying the states and controls of our env's own timed run \
         (same reset states, same random controls, `frame_skip` calls per action; the time of the \
         resets excluded), divided by `frame_skip`. Free-running `mj_step` would not bound the env: \
         a fallen Hopper or Walker2d lies in contact with the floor and steps slower than the \
         upright states that resets keep bringing back.\n\
         - **ours**: `Env::step` with those actions and `Env::reset` at every episode end, all \
         included. Ant also pays one `mj_rnePostConstraint` per step (its observation and contact \
         cost read `cfrc_ext`), which the bound does not contain.\n\
         - **Gymnasium**: `gymnasium.make(id)` (with its `TimeLimit`, `OrderEnforcing` and \
         `PassiveEnvChecker` wrappers) stepped from a Python loop with float64 actions, resets \
         included.\n\
         - **VecEnv**: steps per second summed over {n} environments, one `VecEnv::step` per \
         batch, auto-reset included. With one thread it steps on the caller; with two, on a rayon \
         pool of two. On a {cpus}-CPU machine two threads can at best double the rate, and less \
         when anything else runs.\n",
        cpus = machine.cpus,
    ));
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn best_rate_counts_steps_per_second() {
        let rate = best_rate(Duration::from_millis(20), 2, || {
            std::thread::sleep(Duration::from_millis(1));
            10
        });
        // about 10 steps per millisecond, at most
        assert!(rate > 1000.0 && rate < 10_500.0, "{rate}");
    }

    #[test]
    fn utc_date_is_iso_formatted() {
        let date = utc_date();
        assert_eq!(date.len(), 10);
        assert!(date.starts_with("20") && date.as_bytes()[4] == b'-' && date.as_bytes()[7] == b'-');
    }

    #[test]
    fn random_actions_stay_in_range() {
        let a = random_actions(&[-1.0, 0.0], &[1.0, 0.5], 100, 3);
        assert_eq!(a.len(), 200);
        assert!(
            a.chunks(2)
                .all(|x| (-1.0..1.0).contains(&x[0]) && (0.0..0.5).contains(&x[1]))
        );
    }
}
