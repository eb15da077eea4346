//! What the segment benchmarks (`transport-bench`, `scale-bench`) share: Hopper-shaped segments,
//! synthetic and real, and the machine's description and CPU use that every report carries.

use mscv_types::{Segment, SegmentHeader, flags};

/// Hopper-shaped segments: 1000 steps, obs 11, act 3.
pub const STEPS: usize = 1000;
pub const OBS: usize = 11;
pub const ACT: usize = 3;

/// A valid Hopper-shaped segment of actor `actor_id` (env 0, seq 0, policy version 0), its
/// values a smooth wave of the right magnitudes.
pub fn hopper_segment(actor_id: u32) -> Segment {
    // values of the right magnitude; the content does not matter to the transport
    let wave = |k: usize, scale: f32| -> Vec<f32> {
        (0..k).map(|i| (i as f32 * 0.37).sin() * scale).collect()
    };
    Segment {
        header: SegmentHeader {
            actor_id,
            env_index: 0,
            episode: 0,
            seq: 0,
            policy_version: 0,
            start_step: 0,
            len: STEPS as u32,
            obs_dim: OBS as u32,
            act_dim: ACT as u32,
            flags: flags::EPISODE_START,
            episode_len: 0,
            episode_return: 0.0,
        },
        obs: wave(STEPS * OBS, 3.0),
        noise: wave(STEPS * ACT, 1.0),
        actions: wave(STEPS * ACT, 1.0),
        logp: wave(STEPS, 2.0),
        rewards: wave(STEPS, 1.0),
        next_obs: wave(OBS, 3.0),
    }
}

/// Real segments: Hopper stepped by a Gaussian policy (std 0.5 around 0), reset when an episode
/// ends, so that the floats are what a compressor meets in practice (the wave of [`hopper_segment`] compresses
/// far better than anything an actor sends).
pub fn hopper_pool(k: usize) -> Result<Vec<Segment>, Box<dyn std::error::Error>> {
    use rand::{Rng, SeedableRng};
    let mut env = mscv_envs::EnvBuilder::new(mscv_envs::EnvId::Hopper).build()?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let mut gauss = move || -> f32 {
        // Box-Muller
        let (u, v): (f64, f64) = (rng.random_range(1e-12..1.0), rng.random());
        ((-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()) as f32
    };
    let mut obs: Vec<f32> = env.reset(Some(7)).iter().map(|&x| x as f32).collect();
    let mut pool = Vec::with_capacity(k);
    for _ in 0..k {
        let mut s = hopper_segment(1);
        s.obs.clear();
        s.noise.clear();
        s.actions.clear();
        s.logp.clear();
        s.rewards.clear();
        for _ in 0..STEPS {
            s.obs.extend_from_slice(&obs);
            let noise: [f32; ACT] = std::array::from_fn(|_| gauss());
            let action: Vec<f64> = noise.iter().map(|&n| 0.5 * n as f64).collect();
            let logp = noise.iter().map(|n| -0.5 * n * n).sum::<f32>()
                - ACT as f32 * (0.5f32.ln() + 0.5 * std::f32::consts::TAU.ln());
            let out = env.step(&action)?;
            s.noise.extend_from_slice(&noise);
            s.actions.extend(action.iter().map(|&a| a as f32));
            s.logp.push(logp);
            s.rewards.push(out.reward as f32);
            obs = if out.terminated || out.truncated {
                env.reset(None).iter().map(|&x| x as f32).collect()
            } else {
                env.obs().iter().map(|&x| x as f32).collect()
            };
        }
        s.next_obs = obs.clone();
        pool.push(s);
    }
    Ok(pool)
}

fn read_first(path: &str, key: &str) -> Option<String> {
    let text = std::fs::read_to_string(path).ok()?;
    text.lines()
        .find(|l| l.starts_with(key))
        .and_then(|l| l.split_once(':'))
        .map(|(_, v)| v.trim().to_string())
}

/// (busy, steal, total) jiffies over all CPUs, from the first line of /proc/stat.
pub fn cpu_jiffies() -> Option<(u64, u64, u64)> {
    let stat = std::fs::read_to_string("/proc/stat").ok()?;
    let v: Vec<u64> = stat
        .lines()
        .next()?
        .split_whitespace()
        .skip(1)
        .filter_map(|x| x.parse().ok())
        .collect();
    // user nice system idle iowait irq softirq steal ...
    let total: u64 = v.iter().take(8).sum();
    let idle = v.get(3)? + v.get(4)?;
    let steal = *v.get(7)?;
    Some((total - idle - steal, steal, total))
}

/// How busy the machine was while the benchmark ran, all processes together.
pub fn cpu_during(before: Option<(u64, u64, u64)>) -> String {
    match (before, cpu_jiffies()) {
        (Some((b0, s0, t0)), Some((b1, s1, t1))) if t1 > t0 => {
            let total = (t1 - t0) as f64;
            format!(
                "CPU during the run (all processes): {:.0} % busy, {:.0} % stolen by the hypervisor",
                100.0 * (b1 - b0) as f64 / total,
                100.0 * (s1 - s0) as f64 / total
            )
        }
        _ => "CPU during the run: unknown".into(),
    }
}

/// The CPU model, cores, memory, kernel and the load average now.
pub fn machine() -> String {
    let cpu = read_first("/proc/cpuinfo", "model name").unwrap_or_else(|| "unknown cpu".into());
    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    let mem = read_first("/proc/meminfo", "MemTotal")
        .and_then(|v| v.split_whitespace().next()?.parse::<u64>().ok())
        .map_or("unknown".into(), |kb| {
            format!("{:.0} GiB", kb as f64 / 1024.0 / 1024.0)
        });
    let kernel = std::fs::read_to_string("/proc/sys/kernel/osrelease")
        .map(|s| s.trim().to_string())
        .unwrap_or_else(|_| "unknown".into());
    let load = std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_else(|_| "unknown".into());
    format!("{cpu}, {cores} cores, {mem} RAM, Linux {kernel}; load average before the run {load}")
}

/// Removes what the benchmark's own resource prefix left: iceoryx2 keeps one small node counter
/// per prefix on purpose.
pub fn remove_prefix_counter(prefix: &str) {
    if let Ok(entries) = std::fs::read_dir("/dev/shm") {
        for entry in entries.flatten() {
            let name = entry.file_name().to_string_lossy().to_string();
            if name.starts_with(prefix) && name.ends_with(".global_mgmt") {
                let _ = std::fs::remove_file(entry.path());
            }
        }
    }
}

/// The `q` quantile of `v` (sorted in place; 0 for none).
pub fn percentile(v: &mut [u64], q: f64) -> u64 {
    if v.is_empty() {
        return 0;
    }
    v.sort_unstable();
    v[((v.len() - 1) as f64 * q).round() as usize]
}

/// Bytes of one segment in shared memory; also the unit of the gRPC MB/s, so that both
/// transports count the same payload (the protobuf encoding is within 0.1 % of it).
pub fn segment_bytes() -> usize {
    std::mem::size_of::<mscv_replay::shm::WireHeader>()
        + Segment::payload_len_for(STEPS, OBS, ACT) * std::mem::size_of::<f32>()
}

/// The opening of a benchmark's report: its begin marker, the note that the benchmark writes
/// what follows, and the command, machine and CPU lines.
pub fn report_head(begin: &str, command: &str, machine: &str, cpu: &str) -> String {
    format!(
        "{begin}\nWritten by the benchmark itself; edit outside the markers.\n\n\
         - command: `{command}`\n\
         - machine: {machine}\n\
         - {cpu}\n"
    )
}

/// Puts `report` between `begin` and `end` in the document `out` (made from `template` where
/// there is none yet) and says where it went.
pub fn write_report(
    out: &str,
    begin: &str,
    end: &str,
    report: &str,
    template: &str,
) -> Result<(), mscv_metrics::MetricsError> {
    mscv_metrics::replace_marked_block(std::path::Path::new(out), begin, end, report, template)?;
    let shown = std::fs::canonicalize(out).map_or(out.to_string(), |p| p.display().to_string());
    println!("wrote {shown}");
    Ok(())
}
