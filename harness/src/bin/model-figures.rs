//! The paper's Figures 2 and 3 from a trained MSCV run: the learned dynamics model rolled out
//! open loop for `--steps` steps from real start states, beside the real trajectory that the
//! same actions produce.
//!
//! From the run's newest checkpoint (policy and model), `--rollouts` start states are taken
//! from real trajectories of the policy (each after a random number of steps of its own
//! episode, so that they lie where the policy goes). From each, the policy's sampled actions
//! step the real environment for `--steps` steps; the model, started from the same real state,
//! is fed the same actions and its own predicted states. Per imagined step j it writes the L2
//! norms of the real and imagined states, the norm of their difference and their cosine (Fig.
//! 2), and the real and predicted rewards (Fig. 3): a csv and four PNGs under `--out`.
//!
//! ```text
//! model-figures --run-dir runs/Hopper-v5-mscv-s0 --out results/figures
//! ```

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use candle_core::{DType, Device, Tensor};
use clap::Parser;
use mscv_algo::{AlgoConfig, Learner, ModelTrainer, PolicyInference};
use mscv_envs::{EnvBuilder, EnvId};
use mscv_learner::checkpoint::Checkpoints;
use mscv_metrics::plot::{Figure, Series, draw_png};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Figures 2 and 3 of the paper from an MSCV run's newest checkpoint.
#[derive(Debug, Parser)]
#[command(name = "model-figures", version)]
struct Cli {
    /// An MSCV run directory (its config.toml and checkpoints/ with model.safetensors).
    #[arg(long)]
    run_dir: PathBuf,
    /// Where the csv and PNGs go (created); files are named after the task.
    #[arg(long, default_value = "results/figures")]
    out: PathBuf,
    /// Imagined steps per rollout (the paper: 15).
    #[arg(long, default_value_t = 15)]
    steps: usize,
    /// Start states, each from its own real episode.
    #[arg(long, default_value_t = 10)]
    rollouts: usize,
    /// The latest step within an episode a start state is drawn at (uniformly from 0).
    #[arg(long, default_value_t = 200)]
    max_start_step: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

/// One rollout: per step j = 0..=steps the real and imagined states, per step j < steps the
/// real and predicted rewards.
struct Rollout {
    real: Vec<Vec<f64>>,
    imagined: Vec<Vec<f64>>,
    rewards: Vec<f64>,
    predicted: Vec<f64>,
}

fn norm(v: &[f64]) -> f64 {
    v.iter().map(|x| x * x).sum::<f64>().sqrt()
}

fn cosine(a: &[f64], b: &[f64]) -> f64 {
    let dot: f64 = a.iter().zip(b).map(|(x, y)| x * y).sum();
    dot / (norm(a) * norm(b)).max(1e-12)
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    if cli.steps == 0 || cli.rollouts == 0 {
        bail!("--steps and --rollouts must be positive");
    }
    let config = mscv_learner::TrainConfig::from_toml_file(&cli.run_dir.join("config.toml"))
        .context("the run directory's config.toml")?;
    let env_id: EnvId = config.env.parse()?;
    let cfg: AlgoConfig = config.algorithm.clone();
    let checkpoints = Checkpoints::new(&cli.run_dir);
    let (state, dir) = checkpoints.latest()?;
    let read =
        |f: &str| Checkpoints::read(&dir, f).with_context(|| format!("{}", dir.join(f).display()));
    let model = ModelTrainer::from_checkpoint(&cfg, &read("model.safetensors")?, DType::F32)
        .context("the run must be an MSCV run (its checkpoints hold model.safetensors)")?;
    let graph = model.model().frozen()?;
    let snapshot =
        Learner::from_checkpoint(cfg.clone(), &read("learner.safetensors")?, DType::F32)?
            .snapshot()?;
    let mut policy = PolicyInference::new(&snapshot)?;
    let mut env = EnvBuilder::new(env_id).build()?;
    let (n, m) = (env.spec().obs_dim, env.spec().act_dim);
    let mut rng = ChaCha8Rng::seed_from_u64(cli.seed);
    let (mut obs, mut act, mut noise) = (vec![0f32; n], vec![0f32; m], vec![0f32; m]);

    let mut rollouts = Vec::new();
    let mut episode = 0u64;
    while rollouts.len() < cli.rollouts {
        episode += 1;
        if episode > 50 * cli.rollouts as u64 {
            bail!(
                "no episode of the policy lasted {} steps past a start state in {} tries",
                cli.steps,
                episode - 1
            );
        }
        env.reset(Some(cli.seed.wrapping_mul(1_000_003).wrapping_add(episode)));
        let start = rng.random_range(0..=cli.max_start_step);
        let mut alive = true;
        let mut r = Rollout {
            real: Vec::new(),
            imagined: Vec::new(),
            rewards: Vec::new(),
            predicted: Vec::new(),
        };
        let mut s_hat: Option<Tensor> = None;
        for t in 0..start + cli.steps {
            for (o, &x) in obs.iter_mut().zip(env.obs()) {
                *o = x as f32;
            }
            policy.sample(&obs, &mut rng, &mut act, &mut noise);
            if t >= start {
                let s = match s_hat.take() {
                    Some(s) => s,
                    None => Tensor::from_slice(&obs, (1, n), &Device::Cpu)?,
                };
                r.real.push(env.obs().to_vec());
                r.imagined.push(
                    s.flatten_all()?
                        .to_vec1::<f32>()?
                        .iter()
                        .map(|&x| x as f64)
                        .collect(),
                );
                let a = Tensor::from_slice(&act, (1, m), &Device::Cpu)?;
                let (s_next, rew) = graph.step(&s, &a)?;
                r.predicted.push(rew.to_vec1::<f32>()?[0] as f64);
                s_hat = Some(s_next);
            }
            let action: Vec<f64> = act.iter().map(|&a| a as f64).collect();
            let out = env.step(&action)?;
            if t >= start {
                r.rewards.push(out.reward);
            }
            if out.terminated || out.truncated {
                alive = false;
                break;
            }
        }
        if !alive {
            continue;
        }
        // the state both reach after the last step
        r.real.push(env.obs().to_vec());
        let last = s_hat.take().expect("an imagined state per step");
        r.imagined.push(
            last.flatten_all()?
                .to_vec1::<f32>()?
                .iter()
                .map(|&x| x as f64)
                .collect(),
        );
        rollouts.push(r);
    }

    std::fs::create_dir_all(&cli.out)?;
    let task = config.env.clone();
    let mut csv = String::from(
        "env,iteration,rollout,step,real_norm,imagined_norm,diff_norm,cosine,real_reward,predicted_reward\n",
    );
    for (i, r) in rollouts.iter().enumerate() {
        for j in 0..=cli.steps {
            let (s, h) = (&r.real[j], &r.imagined[j]);
            let diff: Vec<f64> = s.iter().zip(h).map(|(a, b)| a - b).collect();
            let (rr, pr) = if j < cli.steps {
                (format!("{}", r.rewards[j]), format!("{}", r.predicted[j]))
            } else {
                (String::new(), String::new())
            };
            csv.push_str(&format!(
                "{task},{},{i},{j},{},{},{},{},{rr},{pr}\n",
                state.iteration,
                norm(s),
                norm(h),
                norm(&diff),
                cosine(s, h)
            ));
        }
    }
    std::fs::write(cli.out.join(format!("{task}-model-rollouts.csv")), &csv)?;

    // per step: the mean over rollouts, the range as the band, each rollout thin
    let series = |name: &str, f: &dyn Fn(&Rollout, usize) -> Option<f64>| {
        let steps = 0..=cli.steps;
        let per_step: Vec<(f64, Vec<f64>)> = steps
            .map(|j| {
                (
                    j as f64,
                    rollouts.iter().filter_map(|r| f(r, j)).collect::<Vec<_>>(),
                )
            })
            .filter(|(_, v)| !v.is_empty())
            .collect();
        Series {
            name: name.to_string(),
            points: per_step
                .iter()
                .map(|(j, v)| (*j, v.iter().sum::<f64>() / v.len() as f64))
                .collect(),
            band: per_step
                .iter()
                .map(|(j, v)| {
                    let lo = v.iter().copied().fold(f64::INFINITY, f64::min);
                    let hi = v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                    (*j, lo, hi)
                })
                .collect(),
            runs: rollouts
                .iter()
                .map(|r| {
                    (0..=cli.steps)
                        .filter_map(|j| f(r, j).map(|y| (j as f64, y)))
                        .collect()
                })
                .collect(),
        }
    };
    let title = |what: &str| format!("{task}, iteration {}: {what}", state.iteration);
    let figures = [
        (
            "state-norms",
            Figure {
                title: title("L2 norms of real and imagined states"),
                x_label: "imagined step".into(),
                y_label: "|s|".into(),
                series: vec![
                    series("real", &|r, j| Some(norm(&r.real[j]))),
                    series("imagined", &|r, j| Some(norm(&r.imagined[j]))),
                ],
                threshold: None,
            },
        ),
        (
            "state-error",
            Figure {
                title: title("norm of the difference"),
                x_label: "imagined step".into(),
                y_label: "|s - s^|".into(),
                series: vec![series("|real - imagined|", &|r, j| {
                    let d: Vec<f64> = r.real[j]
                        .iter()
                        .zip(&r.imagined[j])
                        .map(|(a, b)| a - b)
                        .collect();
                    Some(norm(&d))
                })],
                threshold: None,
            },
        ),
        (
            "state-cosine",
            Figure {
                title: title("cosine of real and imagined states"),
                x_label: "imagined step".into(),
                y_label: "cos(s, s^)".into(),
                series: vec![series("cosine", &|r, j| {
                    Some(cosine(&r.real[j], &r.imagined[j]))
                })],
                threshold: None,
            },
        ),
        (
            "rewards",
            Figure {
                title: title("real and predicted rewards"),
                x_label: "step".into(),
                y_label: "reward".into(),
                series: vec![
                    series("real", &|r, j| r.rewards.get(j).copied()),
                    series("predicted", &|r, j| r.predicted.get(j).copied()),
                ],
                threshold: None,
            },
        ),
    ];
    for (name, fig) in &figures {
        let png = cli.out.join(format!("{task}-{name}.png"));
        draw_png(&png, fig)?;
        println!("wrote {}", png.display());
    }
    // one line a reader can quote
    let last = cli.steps;
    let mean =
        |f: &dyn Fn(&Rollout) -> f64| rollouts.iter().map(f).sum::<f64>() / rollouts.len() as f64;
    println!(
        "{task} iteration {}: after {last} imagined steps, mean |s - s^| / |s| = {:.3}, mean cosine = {:.4}; reward error over the rollout |r - r^| mean {:.3} (|r| mean {:.3})",
        state.iteration,
        mean(&|r| {
            let d: Vec<f64> = r.real[last]
                .iter()
                .zip(&r.imagined[last])
                .map(|(a, b)| a - b)
                .collect();
            norm(&d) / norm(&r.real[last]).max(1e-12)
        }),
        mean(&|r| cosine(&r.real[last], &r.imagined[last])),
        mean(&|r| r
            .rewards
            .iter()
            .zip(&r.predicted)
            .map(|(a, b)| (a - b).abs())
            .sum::<f64>()
            / r.rewards.len() as f64),
        mean(&|r| r.rewards.iter().map(|a| a.abs()).sum::<f64>() / r.rewards.len() as f64),
    );
    Ok(())
}
