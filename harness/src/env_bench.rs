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

use mscv_envs::{Env, EnvBuilder, EnvError, EnvId, VecEnv};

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
    /// Our [`Env`] on one core, measured alternating with the bound.
    pub env_interleaved: f64,
    /// Our fraction of the bound: the median over chunks of physics time over env time.
    pub fraction_of_bound: f64,
    /// Our [`Env`] on one core, best of rounds as the Gymnasium env is measured.
    pub env: f64,
    /// Gymnasium's Python env on one core, or why it was not measured.
    pub gymnasium: Result<f64, String>,
    /// [`VecEnv`] with one thread, per second of wall time.
    pub vec_1: f64,
    /// [`VecEnv`] with two threads, per second of wall time.
    pub vec_2: f64,
    /// [`VecEnv`] with one thread, per second of the process's CPU time.
    pub vec_1_cpu: f64,
    /// [`VecEnv`] with two threads, per second of the process's CPU time (of both threads).
    pub vec_2_cpu: f64,
    /// Wall-clock speed-up of two threads over one: the median over alternating slices.
    pub vec_speed_up: f64,
    /// The per-CPU-second rate of two threads over that of one, median over the slices: how
    /// much of the second thread's CPU time does useful work, half the speed-up a quiet machine
    /// would give.
    pub vec_cpu_share: f64,
}

/// CPU time the calling thread has used. Single-thread rates are steps per CPU-second: a busy
/// machine deschedules the thread but does not bill it for the wait, so they hold up under load
/// (cache pollution by other processes remains).
pub fn thread_cpu_time() -> Duration {
    cpu_clock(CLOCK_THREAD_CPUTIME_ID)
}

/// CPU time all threads of this process have used.
pub fn process_cpu_time() -> Duration {
    cpu_clock(CLOCK_PROCESS_CPUTIME_ID)
}

const CLOCK_PROCESS_CPUTIME_ID: i32 = 2;
const CLOCK_THREAD_CPUTIME_ID: i32 = 3;

#[cfg(target_os = "linux")]
fn cpu_clock(clock: i32) -> Duration {
    #[repr(C)]
    struct Timespec {
        sec: i64,
        nsec: i64,
    }
    unsafe extern "C" {
        fn clock_gettime(clock: i32, tp: *mut Timespec) -> i32;
    }
    let mut ts = Timespec { sec: 0, nsec: 0 };
    // SAFETY: clock_gettime writes one timespec (two 64-bit fields on 64-bit Linux) into `ts`.
    let rc = unsafe { clock_gettime(clock, &mut ts) };
    assert_eq!(rc, 0, "clock_gettime({clock}) failed");
    Duration::new(ts.sec as u64, ts.nsec as u32)
}

/// Wall time since the first call, where no CPU clock is wired up.
#[cfg(not(target_os = "linux"))]
fn cpu_clock(_clock: i32) -> Duration {
    static START: std::sync::OnceLock<Instant> = std::sync::OnceLock::new();
    START.get_or_init(Instant::now).elapsed()
}

/// Runs `f` (which does some work and returns how many steps it took) repeatedly for `round` of
/// thread CPU time, `rounds` times after a short warm-up, and returns the best rate.
fn best_rate(round: Duration, rounds: usize, mut f: impl FnMut() -> usize) -> f64 {
    let warm_up = thread_cpu_time();
    while thread_cpu_time() - warm_up < round / 4 {
        f();
    }
    (0..rounds.max(1))
        .map(|_| {
            let start = thread_cpu_time();
            let mut steps = 0;
            while thread_cpu_time() - start < round {
                steps += f();
            }
            steps as f64 / (thread_cpu_time() - start).as_secs_f64()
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

/// Steps per alternation of [`env_and_bound`]: long enough to time, short enough that both
/// halves see the same disturbance from other work on the machine.
const CHUNK: usize = 64;

/// Our env's rate and the raw `mj_step` rate on the very same trajectory, in thread CPU time,
/// measured in alternating chunks so that other work on the machine disturbs both alike.
///
/// A shadow `MjData` replays each chunk right after the env ran it: the same controls, the same
/// reset states at the same steps, `frame_skip` `mj_step` calls per action, with only the
/// `mj_step` calls timed. Free-running `mj_step` would not bound the env: it would visit other
/// states (a fallen Hopper lies in contact with the floor and steps slower than the upright
/// states resets bring back). The shadow must end each chunk in the env's exact state, which is
/// checked. Returns our rate, the `mj_step` rate, and the median over chunks of our fraction of
/// the bound (each chunk's physics time over its env time), which resists bursts of
/// disturbance better than the ratio of the totals.
fn env_and_bound(
    env: &mut Env,
    model: &Arc<MjModel>,
    actions: &[f64],
    total: Duration,
) -> (f64, f64, f64) {
    let (a, frame_skip) = (env.spec().act_dim, env.spec().frame_skip);
    let (nq, nv) = (env.qpos().len(), env.qvel().len());
    let sync = |data: &mut MjData<Arc<MjModel>>, qpos: &[f64], qvel: &[f64]| {
        data.reset();
        data.qpos_mut().copy_from_slice(qpos);
        data.qvel_mut().copy_from_slice(qvel);
        data.forward();
    };
    let mut shadow = MjData::new(model.clone());
    env.reset(Some(0));
    sync(&mut shadow, env.qpos(), env.qvel());
    let (mut resets, mut states) = (Vec::new(), Vec::new());
    let (mut env_time, mut physics_time, mut steps) = (Duration::ZERO, Duration::ZERO, 0);
    let mut ratios = Vec::new();
    while env_time < total {
        let (env_before, physics_before) = (env_time, physics_time);
        resets.clear();
        states.clear();
        let start = thread_cpu_time();
        for k in 0..CHUNK {
            let j = (steps + k) % ACTION_BUFFER * a;
            if env.step(&actions[j..j + a]).expect("valid action").done() {
                env.reset(None);
                resets.push(k);
                states.extend_from_slice(env.qpos());
                states.extend_from_slice(env.qvel());
            }
        }
        env_time += thread_cpu_time() - start;

        let mut next_reset = resets.iter().zip(states.chunks(nq + nv)).peekable();
        let mut start = thread_cpu_time();
        for k in 0..CHUNK {
            let j = (steps + k) % ACTION_BUFFER * a;
            shadow.ctrl_mut().copy_from_slice(&actions[j..j + a]);
            for _ in 0..frame_skip {
                shadow.step();
            }
            if let Some((_, state)) = next_reset.next_if(|(r, _)| **r == k) {
                physics_time += thread_cpu_time() - start;
                sync(&mut shadow, &state[..nq], &state[nq..]);
                start = thread_cpu_time();
            }
        }
        physics_time += thread_cpu_time() - start;
        assert!(
            shadow.qpos() == env.qpos() && shadow.qvel() == env.qvel(),
            "the physics replay left the env's trajectory"
        );
        steps += CHUNK;
        ratios.push(
            (physics_time - physics_before).as_secs_f64() / (env_time - env_before).as_secs_f64(),
        );
    }
    (
        steps as f64 / env_time.as_secs_f64(),
        (steps * frame_skip) as f64 / physics_time.as_secs_f64(),
        median(&mut ratios),
    )
}

/// Steps per second of `vec_env` with random action batches, one round.
fn vec_env_round(vec_env: &mut VecEnv, batches: &[f64], round: Duration) -> VecTotals {
    let width = vec_env.num_envs() * vec_env.spec().act_dim;
    let count = batches.len() / width;
    let (cpu, start, mut steps, mut b) = (process_cpu_time(), Instant::now(), 0, 0);
    while start.elapsed() < round {
        vec_env
            .step(&batches[b * width..(b + 1) * width])
            .expect("valid batch");
        b = (b + 1) % count;
        steps += vec_env.num_envs();
    }
    VecTotals {
        steps,
        wall: start.elapsed(),
        cpu: process_cpu_time() - cpu,
    }
}

/// Slices per round in the alternating [`VecEnv`] measurement.
const VEC_SLICES: usize = 10;

/// The median; sorts `values`.
fn median(values: &mut [f64]) -> f64 {
    values.sort_by(f64::total_cmp);
    values[values.len() / 2]
}

/// Steps, wall time and process CPU time of [`VecEnv`] rounds.
#[derive(Clone, Copy, Debug, Default)]
struct VecTotals {
    steps: usize,
    wall: Duration,
    cpu: Duration,
}

impl std::ops::AddAssign for VecTotals {
    fn add_assign(&mut self, other: Self) {
        self.steps += other.steps;
        self.wall += other.wall;
        self.cpu += other.cpu;
    }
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
    let actions = random_actions(&low, &high, ACTION_BUFFER, 1);
    let (round, rounds) = (options.round, options.rounds.max(1));

    let (env_interleaved, mj_steps, fraction_of_bound) =
        env_and_bound(&mut env, &model, &actions, round * rounds as u32);
    // Our env alone, measured as the Gymnasium env is (best of rounds), for that comparison.
    let a = low.len();
    env.reset(Some(0));
    let mut i = 0;
    let env_best = best_rate(round, rounds, || {
        for _ in 0..CHUNK {
            let outcome = env
                .step(&actions[i * a..(i + 1) * a])
                .expect("valid action");
            if outcome.done() {
                env.reset(None);
            }
            i = (i + 1) % ACTION_BUFFER;
        }
        CHUNK
    });
    let gymnasium = match &options.python {
        Some(python) => gymnasium_rate(python, id, options),
        None => Err("no Python (--no-python, or no .deps/venv: run scripts/setup.sh)".into()),
    };

    // One and two threads in short alternating slices, for the same reason as
    // `env_and_bound`; the ratios are medians over the pairs of slices.
    let n = options.vec_envs;
    let batches = random_actions(&low, &high, n * 64, 2);
    let mut one = VecEnv::new(&builder, n, 1, 0)?;
    let mut two = VecEnv::new(&builder, n, 2, 0)?;
    vec_env_round(&mut one, &batches, round / 4);
    vec_env_round(&mut two, &batches, round / 4);
    let per = |steps: usize, time: Duration| steps as f64 / time.as_secs_f64();
    let (mut totals_1, mut totals_2) = (VecTotals::default(), VecTotals::default());
    let (mut speed_ups, mut shares) = (Vec::new(), Vec::new());
    for _ in 0..rounds * VEC_SLICES {
        let a = vec_env_round(&mut one, &batches, round / VEC_SLICES as u32);
        let b = vec_env_round(&mut two, &batches, round / VEC_SLICES as u32);
        speed_ups.push(per(b.steps, b.wall) / per(a.steps, a.wall));
        shares.push(per(b.steps, b.cpu) / per(a.steps, a.cpu));
        totals_1 += a;
        totals_2 += b;
    }

    Ok(TaskRates {
        id,
        mj_steps,
        bound: mj_steps / id.frame_skip() as f64,
        env_interleaved,
        fraction_of_bound,
        env: env_best,
        gymnasium,
        vec_1: per(totals_1.steps, totals_1.wall),
        vec_2: per(totals_2.steps, totals_2.wall),
        vec_1_cpu: per(totals_1.steps, totals_1.cpu),
        vec_2_cpu: per(totals_2.steps, totals_2.cpu),
        vec_speed_up: median(&mut speed_ups),
        vec_cpu_share: median(&mut shares),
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
    # thread CPU time, as the Rust side measures
    steps, start = 0, time.thread_time()
    while time.thread_time() - start < duration:
        for _ in range(64):
            _, _, terminated, truncated, _ = env.step(actions[i])
            if terminated or truncated:
                env.reset()
            i = (i + 1) % 4096
        steps += 64
    return steps / (time.thread_time() - start)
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
    /// Whether the scheduler shares CPU time between sessions rather than threads
    /// (`kernel.sched_autogroup_enabled`).
    pub autogroup: bool,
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
            autogroup: std::fs::read_to_string("/proc/sys/kernel/sched_autogroup_enabled")
                .is_ok_and(|v| v.trim() == "1"),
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
         {}; after: {load_after}.\n- MuJoCo 3.17.0; Gymnasium 1.4.0 from `.deps/venv`; {} build.\n\
         - {} rounds of {:.1} s per measurement after a warm-up; see the notes below the table.\n\n",
        machine.cpus,
        machine.cpu_model,
        machine.load,
        if cfg!(debug_assertions) {
            "dev profile (opt-level 2, debug assertions)"
        } else {
            "release"
        },
        options.rounds,
        options.round.as_secs_f64(),
    ));
    let busy = |load: &str, above: f64| {
        load.split_whitespace()
            .next()
            .and_then(|l| l.parse::<f64>().ok())
            .is_some_and(|l| l > above)
    };
    // The run itself keeps one CPU busy (two in the VecEnv part), which lifts the 1-minute load
    // it ends on to about 1 on an otherwise idle machine.
    if busy(&machine.load, 0.5) || busy(load_after, 1.5) {
        out.push_str(
            "**The machine was busy during the run** (1-minute load above 0.5 before it, or \
             above 1.5 after it, the run's own load included): other processes took CPU time, so \
             the rates, and most of all the two-thread scaling, are lower than on a quiet machine.",
        );
        if machine.autogroup {
            out.push_str(
                " The kernel's autogroup scheduling (`kernel.sched_autogroup_enabled = 1`) shares \
                 the CPUs between sessions, not threads: while other sessions keep both CPUs busy, \
                 a second thread of ours gets no more CPU time than the first had alone, so the \
                 wall-clock speed-up cannot show what two threads do; the useful share of their \
                 CPU time can.",
            );
        }
        out.push_str("\n\n");
    }
    out.push_str(
        "## One core\n\n\
         | Task | mj_step/s | bound | ours, alternating with the bound | ours / bound \
         | ours, best round | Gymnasium, best round | ours / Gymnasium |\n\
         |---|---:|---:|---:|---:|---:|---:|---:|\n",
    );
    for r in rates {
        let (gym, ratio) = match &r.gymnasium {
            Ok(g) => (thousands(*g), format!("{:.2}x", r.env / g)),
            Err(_) => ("n/a".into(), "n/a".into()),
        };
        out.push_str(&format!(
            "| {} | {} | {} | {} | **{:.3}** | {} | {} | **{}** |\n",
            r.id,
            thousands(r.mj_steps),
            thousands(r.bound),
            thousands(r.env_interleaved),
            r.fraction_of_bound,
            thousands(r.env),
            gym,
            ratio,
        ));
    }
    let n = options.vec_envs;
    out.push_str(&format!(
        "\n## VecEnv, {n} environments\n\n\
         | Task | 1 thread | 2 threads | speed-up (wall) | 1 thread, per CPU-s | 2 threads, per CPU-s \
         | useful share of 2 threads' CPU |\n\
         |---|---:|---:|---:|---:|---:|---:|\n"
    ));
    for r in rates {
        out.push_str(&format!(
            "| {} | {} | {} | **{:.2}x** | {} | {} | **{:.2}** |\n",
            r.id,
            thousands(r.vec_1),
            thousands(r.vec_2),
            r.vec_speed_up,
            thousands(r.vec_1_cpu),
            thousands(r.vec_2_cpu),
            r.vec_cpu_share,
        ));
    }
    for r in rates {
        if let Err(why) = &r.gymnasium {
            out.push_str(&format!("\n{}: Gymnasium not measured: {why}\n", r.id));
        }
    }
    out.push_str(&format!(
        "\n## Reading the table\n\n\
         Rates are environment steps per second (k = thousand) unless named otherwise. On one \
         core they are per second of the stepping thread's CPU time (`CLOCK_THREAD_CPUTIME_ID`, \
         Python's `time.thread_time()`), so time the thread spends descheduled on a busy machine \
         does not count. The VecEnv rates are per second of wall time, or where named per second \
         of the process's CPU time.\n\n\
         - **bound**: `mj_step` alone on the very trajectory our env runs: a shadow `MjData` replays \
         each chunk of {CHUNK} env steps right after the env ran it, with the same controls and the \
         same reset states at the same steps, `frame_skip` calls per action, only the `mj_step` \
         calls timed; divided by `frame_skip`. The two alternate every chunk, so other work on the \
         machine disturbs both alike; **ours / bound** is the median over chunks of the chunk's \
         physics time over its env time. \
         (Free-running `mj_step` would not bound the env: a fallen Hopper or Walker2d lies in \
         contact with the floor and steps slower than the upright states resets bring back.)\n\
         - **ours**: `Env::step` with random actions uniform in the action range and `Env::reset` \
         at every episode end, everything included. Ant also pays one `mj_rnePostConstraint` per \
         step (its observation and contact cost read `cfrc_ext`), which the bound does not \
         contain.\n\
         - **Gymnasium**: `gymnasium.make(id)` (with its `TimeLimit`, `OrderEnforcing` and \
         `PassiveEnvChecker` wrappers) stepped from a Python loop with float64 actions, resets \
         included, in a child process; compared with ours measured the same way (best of \
         {rounds} rounds of {secs:.1} s).\n\
         - **VecEnv**: steps per second summed over {n} environments, one `VecEnv::step` per \
         batch, auto-reset included, one and two threads alternating in slices of {slice:.1} s \
         (the ratios are medians over the pairs of slices). With one thread \
         it steps on the caller; with two, on a rayon pool of two. On a {cpus}-CPU machine two \
         threads can at best double the wall-clock rate, and less when anything else runs. The \
         per-CPU-second rates divide by the CPU time of the whole process instead: their ratio, \
         the useful share, is what the second thread adds when it has a core to itself (1.00 \
         would be a speed-up of exactly 2), and holds up on a busy machine; a thread sleeping for want \
         of work does not show in it.\n",
        cpus = machine.cpus,
        slice = options.round.as_secs_f64() / VEC_SLICES as f64,
        rounds = options.rounds,
        secs = options.round.as_secs_f64(),
    ));
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn best_rate_counts_steps_per_second() {
        let rate = best_rate(Duration::from_millis(20), 2, || {
            let start = thread_cpu_time();
            while thread_cpu_time() - start < Duration::from_micros(100) {}
            10
        });
        // 10 steps per 100 us of CPU time, a little less with the clock reads
        assert!(rate > 50_000.0 && rate < 100_001.0, "{rate}");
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
