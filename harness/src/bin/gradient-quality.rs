//! Gradient quality at fixed policies: how close one batch's policy gradient g and TRPO
//! search direction x = (F + damping)^-1 g come to the direction many batches of the same
//! policy agree on, for TRPO and each MSCV estimator, at several batch sizes.
//!
//! For each checkpoint of an MSCV run (policy, model, off-policy value) and each batch size
//! b, it collects `--batches` independent batches of b steps with that policy, computes every
//! variant's g and x on each, and writes per (checkpoint, size, variant):
//!
//! - `cos_g`, `cos_x`: the mean over batches of the cosine between the batch's g (x) and the
//!   mean of the other batches' (leave-one-out, so that a batch is not compared with itself);
//! - `cos_g_ref`, `cos_x_ref`: the mean over batches of the cosine between one batch's g (x)
//!   and the reference, the first variant's mean over `--reference-batches` batches collected
//!   apart from the measured ones (so that no estimator shares the reference's noise): bias and
//!   noise together, the number that says whose step goes where the gradient is. Put the least
//!   biased estimator first (`mc:algo=trpo,gae_lambda=1`, Monte Carlo returns). A row
//!   `reference:<name>` gives the reference's own quality: its leave-one-out cosines, and in
//!   the `cos_*_ref` columns 1 / sqrt(1 + r / n), the cosine to the true mean its
//!   noise-to-signal ratio r allows (every `cos_*_ref` is lowered by about this factor);
//! - `cos_mean_g_ref`: cosine between the variant's mean g and the reference: where the
//!   estimator aims, whatever its noise (a biased signal shows here);
//! - `rel_var_g`, `rel_var_x`: sum of the per-coordinate variances across the batches over
//!   |mean|^2, the noise-to-signal ratio one batch carries; its inverse is how many batches one
//!   needs for a unit signal-to-noise ratio;
//! - the estimator's own diagnostics, averaged: k, eta, corr(A^, A-bar), Var(A^ - eta A-bar) /
//!   Var(A^);
//! - with `--paired NAME`, the bias test of a control variate: `cv_bias_z2`, the mean over
//!   coordinates of the squared t-statistic of mean(g(variant) - g(NAME)) over the batches
//!   (about (B - 1) / (B - 3) for B batches where that difference has mean zero, as an unbiased
//!   control variate's does against the same estimator without it), `cv_bias_rel`
//!   |mean difference| / |mean g(NAME)|, and `cv_bias_cos_ref`, the difference's cosine to
//!   the reference (which way a bias points);
//! - `seconds_per_batch`: the variant's own gradient and direction time per batch.
//!
//! A variant with `model=exact` steps its imagined rollouts with the task's own simulator (a
//! perfect model; `algorithm.mscv.model`), against the same batches and value function.
//!
//! Every variant sees the same batches, model and value function, so differences between
//! variants are the estimators', not the data's.
//!
//! `gradient-quality --run-dir runs/Hopper-v5-mscv-s0 --at 10,30 --sizes 1000,2000,5000
//!  --batches 20 --variant mc:algo=trpo,gae_lambda=1 --variant trpo:algo=trpo --variant mscv
//!  --out results/cv-study/quality.csv`

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use candle_core::DType;
use clap::Parser;
use mscv_actor::RolloutWorker;
use mscv_algo::config::ModelSource;
use mscv_algo::exact::SharedExactModel;
use mscv_algo::quality::{agreement, cosine, mean};
use mscv_algo::{
    Algo, AlgoConfig, DynamicsModel, Learner, ModelTrainer, PolicyInference, ValueTrainer,
};
use mscv_envs::{EnvBuilder, EnvId};
use mscv_learner::checkpoint::Checkpoints;
use mscv_metrics::plot::{Figure, Series, draw_png};
use mscv_types::Batch;

#[derive(Parser, Debug)]
#[command(about = "Policy-gradient quality of TRPO and MSCV estimators at fixed policies")]
struct Cli {
    /// An MSCV run directory with checkpoints (`checkpoints/iter-N/`).
    #[arg(long)]
    run_dir: PathBuf,
    /// Iterations whose checkpoints to measure at (default: the latest).
    #[arg(long, value_delimiter = ',')]
    at: Vec<u64>,
    /// Batch sizes in environment steps (multiples of the actor's 8 environments).
    #[arg(long, value_delimiter = ',', default_value = "1000,2000,5000")]
    sizes: Vec<usize>,
    /// Independent batches per size.
    #[arg(long, default_value_t = 20)]
    batches: usize,
    /// An estimator: `name` or `name:key=value,key=value` with keys of `[algorithm.mscv]`,
    /// `algo=trpo|mscv`, `gamma`, `gae_lambda` and `max_kl`. Repeat for several; default: TRPO
    /// and the default MSCV. The first also makes the reference every variant is measured against
    /// (`cos_*_ref`: each batch's cosine to the first variant's mean over the separate
    /// `--reference-batches`), so put the least biased estimator first, e.g.
    /// `mc:algo=trpo,gae_lambda=1` (Monte Carlo returns).
    #[arg(long = "variant")]
    variants: Vec<String>,
    /// The csv to write (the directory is created); a PNG per checkpoint goes beside it
    /// (`<out stem>-iter<N>.png`: `cos_g_ref`, one batch's gradient against the reference, by
    /// batch size per variant).
    #[arg(long)]
    out: PathBuf,
    /// Batches of the reference (the first variant's mean), collected apart from the measured ones.
    #[arg(long, default_value_t = 40)]
    reference_batches: usize,
    /// Steps per reference batch (default: the largest of `--sizes`).
    #[arg(long)]
    reference_size: Option<usize>,
    /// A variant every other one is paired with, batch by batch: the `cv_bias_*` columns
    /// measure the mean of d = g(variant) - g(paired) on the same batches. With the paired one
    /// the same estimator without the control variate (`nocv:control_variate=false`), d is the
    /// control variate's own contribution G2 - eta grad log pi A-bar, whose mean is zero for an
    /// unbiased control variate: that is a bias test far more sensitive than any cosine.
    #[arg(long)]
    paired: Option<String>,
    /// Seed of the environments' resets and the policy's noise for the collected batches.
    #[arg(long, default_value_t = 1_000_003)]
    seed: u64,
}

/// Each batch's g and x, and the mean diagnostics k, eta, corr, var_ratio and the value's
/// explained variance.
type Measured = (Vec<Vec<f64>>, Vec<Vec<f64>>, [f64; 5]);

/// An estimator to measure.
#[derive(Debug, Clone)]
struct Variant {
    name: String,
    algo: Algo,
    cfg: AlgoConfig,
}

fn parse_variant(spec: &str, base: &AlgoConfig) -> Result<Variant> {
    let (name, rest) = spec.split_once(':').unwrap_or((spec, ""));
    let mut algo = Algo::Mscv;
    let mut table: toml::Table = toml::Table::try_from(base.clone())?;
    for kv in rest.split(',').filter(|s| !s.is_empty()) {
        let (k, v) = kv
            .split_once('=')
            .with_context(|| format!("variant {name}: {kv} is not key=value"))?;
        let value: toml::Value = v
            .parse::<i64>()
            .map(toml::Value::Integer)
            .or_else(|_| v.parse::<f64>().map(toml::Value::Float))
            .or_else(|_| v.parse::<bool>().map(toml::Value::Boolean))
            .unwrap_or_else(|_| toml::Value::String(v.to_string()));
        match k {
            "algo" => {
                algo = match v {
                    "trpo" => Algo::Trpo,
                    "mscv" => Algo::Mscv,
                    other => bail!("variant {name}: unknown algo {other}"),
                }
            }
            "gamma" | "gae_lambda" => {
                table.insert(k.into(), value);
            }
            "max_kl" => {
                table
                    .get_mut("trpo")
                    .and_then(|t| t.as_table_mut())
                    .context("config has no [trpo]")?
                    .insert("max_kl".into(), value);
            }
            _ => {
                table
                    .get_mut("mscv")
                    .and_then(|t| t.as_table_mut())
                    .context("config has no [mscv]")?
                    .insert(k.into(), value);
            }
        }
    }
    let cfg: AlgoConfig = table
        .try_into()
        .with_context(|| format!("variant {name}: {rest}"))?;
    cfg.validate()
        .with_context(|| format!("variant {name}: {rest}"))?;
    Ok(Variant {
        name: name.to_string(),
        algo,
        cfg,
    })
}

/// `count` batches of `steps` steps each, acted by `policy`, every one from fresh resets of its
/// own random stream.
fn collect(
    builder: &EnvBuilder,
    policy: &mscv_algo::PolicySnapshot,
    steps: usize,
    count: usize,
    seed: u64,
) -> Result<Vec<Batch>> {
    const ENVS: usize = 8;
    if !steps.is_multiple_of(ENVS) {
        bail!("batch size {steps} is not a multiple of {ENVS} environments");
    }
    let (n, m) = (policy.obs_dim(), policy.act_dim());
    let mut out = Vec::with_capacity(count);
    for b in 0..count {
        let mut worker = RolloutWorker::new(
            builder,
            ENVS,
            2,
            seed.wrapping_add((b as u64).wrapping_mul(7919)),
            0,
            steps,
        )?;
        let mut acting = PolicyInference::new(policy)?;
        let mut segments = Vec::new();
        for _ in 0..steps / ENVS {
            worker.step(&mut acting, &mut |s| segments.push(s))?;
        }
        worker.flush(&mut |s| segments.push(s));
        let mut batch = Batch::new(policy.version, n, m);
        for s in &segments {
            batch.push_segment(s, s.len())?;
        }
        out.push(batch);
    }
    Ok(out)
}

/// The mean of d_b = gs[b] - paired[b] over the batches b: (the mean over coordinates of
/// (mean d_i / se_i)^2, |mean d| / |mean paired|, cos(mean d, reference)). The first is
/// about (B - 1) / (B - 3) for B batches where E[d] = 0 (t-statistics squared), far above
/// where d has a mean; the last says which way a bias points relative to the gradient.
fn paired_bias(gs: &[Vec<f64>], paired: &[Vec<f64>], reference: &[f64]) -> (f64, f64, f64) {
    let ds: Vec<Vec<f64>> = gs
        .iter()
        .zip(paired)
        .map(|(g, p)| g.iter().zip(p).map(|(a, b)| a - b).collect())
        .collect();
    let (n, md) = (ds.len() as f64, mean(&ds));
    let (mut z2, mut dims) = (0.0, 0usize);
    for i in 0..md.len() {
        let var = ds.iter().map(|d| (d[i] - md[i]).powi(2)).sum::<f64>() / (n - 1.0);
        if var > 0.0 {
            z2 += md[i] * md[i] / (var / n);
            dims += 1;
        }
    }
    let norm = |v: &[f64]| v.iter().map(|x| x * x).sum::<f64>().sqrt();
    (
        z2 / dims.max(1) as f64,
        norm(&md) / norm(&mean(paired)).max(1e-300),
        cosine(&md, reference),
    )
}

fn main() -> Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into()),
        )
        .init();
    let cli = Cli::parse();
    if cli.batches < 3 || cli.reference_batches < 3 {
        bail!("--batches and --reference-batches must be at least 3");
    }
    let config = mscv_learner::TrainConfig::from_toml_file(&cli.run_dir.join("config.toml"))?;
    let env_id: EnvId = config.env.parse()?;
    let builder = EnvBuilder::new(env_id);
    let base = config.algorithm.clone();
    let specs = if cli.variants.is_empty() {
        vec!["trpo:algo=trpo".to_string(), "mscv".to_string()]
    } else {
        cli.variants.clone()
    };
    let variants: Vec<Variant> = specs
        .iter()
        .map(|s| {
            let mut v = parse_variant(s, &base)?;
            mscv_learner::config::fill_task_continuation(&mut v.cfg, env_id);
            Ok(v)
        })
        .collect::<Result<_>>()?;
    let paired_index = match &cli.paired {
        Some(name) => Some(
            variants
                .iter()
                .position(|v| &v.name == name)
                .with_context(|| format!("--paired {name}: no variant of that name"))?,
        ),
        None => None,
    };
    let checkpoints = Checkpoints::new(&cli.run_dir);
    let dirs: Vec<(u64, PathBuf)> = if cli.at.is_empty() {
        let (state, dir) = checkpoints.latest()?;
        vec![(state.iteration, dir)]
    } else {
        cli.at
            .iter()
            .map(|&i| (i, checkpoints.dir().join(format!("iter-{i:06}"))))
            .collect()
    };
    if let Some(parent) = cli.out.parent() {
        std::fs::create_dir_all(parent)?;
    }
    let mut csv = String::from(
        "env,iteration,batch_steps,variant,batches,cos_g,cos_g_se,cos_x,cos_x_se,cos_mean_g_ref,cos_g_ref,cos_x_ref,rel_var_g,rel_var_x,k,eta,corr,var_ratio,value_explained_variance,cv_bias_z2,cv_bias_rel,cv_bias_cos_ref,seconds_per_batch\n",
    );
    let mut points: Vec<(u64, String, usize, f64, f64)> = Vec::new();
    for (iteration, dir) in dirs {
        let read = |f: &str| {
            Checkpoints::read(&dir, f).with_context(|| format!("{}", dir.join(f).display()))
        };
        let start = Instant::now();
        let model =
            ModelTrainer::from_checkpoint(&base, &read("model.safetensors")?, DType::F32)
                .context("the run must be an MSCV run (its checkpoints hold model.safetensors)")?;
        let value = ValueTrainer::from_checkpoint(&base, &read("value.safetensors")?, DType::F32)?;
        let learner_bytes = read("learner.safetensors")?;
        let snapshot =
            Learner::from_checkpoint(base.clone(), &learner_bytes, DType::F32)?.snapshot()?;
        let model: &DynamicsModel = model.model();
        let simulator = variants
            .iter()
            .any(|v| v.cfg.mscv.model == ModelSource::Exact)
            .then(|| mscv_learner::simulator::Simulator::new(&builder, 2))
            .transpose()?
            .map(|s| -> SharedExactModel { std::sync::Arc::new(s) });
        let measure = |v: &Variant, batches: &[Batch]| -> Result<Measured> {
            let mut learner = Learner::from_checkpoint(v.cfg.clone(), &learner_bytes, DType::F32)?;
            if let Some(sim) = &simulator {
                learner.set_exact_model(sim.clone());
            }
            let (mut gs, mut xs, mut diag) = (Vec::new(), Vec::new(), [0.0f64; 5]);
            for b in batches {
                let d = learner.direction(b, model, value.value(), v.algo)?;
                diag[0] += d.k as f64;
                diag[1] += d.eta;
                diag[2] += d.corr.unwrap_or(f64::NAN);
                diag[3] += d.var_ratio;
                diag[4] += d.value_explained_variance;
                gs.push(d.g);
                xs.push(d.x);
            }
            diag.iter_mut().for_each(|d| *d /= batches.len() as f64);
            Ok((gs, xs, diag))
        };
        // The reference: the first variant's mean over batches of their own, so that its noise
        // is independent of every measured batch's (a reference made of the measured batches
        // would favour the estimators that share its noise).
        let ref_size = cli
            .reference_size
            .unwrap_or(*cli.sizes.iter().max().unwrap_or(&5000));
        let ref_batches = collect(
            &builder,
            &snapshot,
            ref_size,
            cli.reference_batches,
            (cli.seed ^ iteration).wrapping_add(0x5eed_0000_0000),
        )?;
        let (rgs, rxs, rdiag) = measure(&variants[0], &ref_batches)?;
        let (ref_g, ref_x) = (mean(&rgs), mean(&rxs));
        drop(ref_batches);
        {
            let (ag, ax) = (agreement(&rgs), agreement(&rxs));
            // a mean of n estimates has 1/n of one estimate's noise-to-signal ratio
            let n = rgs.len() as f64;
            let line = format!(
                "{},{iteration},{ref_size},reference:{},{},{:.5},{:.5},{:.5},{:.5},1,{:.5},{:.5},{:.4},{:.4},{:.3},{:.3},{:.4},{:.4},{:.4},,,,\n",
                config.env,
                variants[0].name,
                rgs.len(),
                ag.loo_cos,
                ag.loo_cos_se,
                ax.loo_cos,
                ax.loo_cos_se,
                1.0 / (1.0 + ag.noise_to_signal / n).sqrt(),
                1.0 / (1.0 + ax.noise_to_signal / n).sqrt(),
                ag.noise_to_signal,
                ax.noise_to_signal,
                rdiag[0],
                rdiag[1],
                rdiag[2],
                rdiag[3],
                rdiag[4]
            );
            eprint!("{line}");
            csv.push_str(&line);
        }
        for &size in &cli.sizes {
            let batches = collect(&builder, &snapshot, size, cli.batches, cli.seed ^ iteration)?;
            let mut measured = Vec::with_capacity(variants.len());
            for v in &variants {
                let t0 = Instant::now();
                let m = measure(v, &batches)?;
                measured.push((m, t0.elapsed().as_secs_f64() / batches.len() as f64));
            }
            let paired = paired_index.map(|i| measured[i].0.0.clone());
            for (v, ((gs, xs, diag), secs)) in variants.iter().zip(measured) {
                let ag = agreement(&gs);
                let ax = agreement(&xs);
                let (cg, cg_se, rg) = (ag.loo_cos, ag.loo_cos_se, ag.noise_to_signal);
                let (cx, cx_se, rx) = (ax.loo_cos, ax.loo_cos_se, ax.noise_to_signal);
                let cos_mean = cosine(&mean(&gs), &ref_g);
                let to_ref = |vs: &[Vec<f64>], r: &[f64]| {
                    let c: Vec<f64> = vs.iter().map(|v| cosine(v, r)).collect();
                    let m = c.iter().sum::<f64>() / c.len() as f64;
                    let se = (c.iter().map(|x| (x - m).powi(2)).sum::<f64>()
                        / (c.len() * (c.len() - 1)) as f64)
                        .sqrt();
                    (m, se)
                };
                let ((cg_ref, cg_ref_se), (cx_ref, _)) = (to_ref(&gs, &ref_g), to_ref(&xs, &ref_x));
                let bias = match &paired {
                    Some(p) => {
                        let b = paired_bias(&gs, p, &ref_g);
                        format!("{:.4},{:.5},{:.4}", b.0, b.1, b.2)
                    }
                    None => ",,".into(),
                };
                let line = format!(
                    "{},{iteration},{size},{},{},{cg:.5},{cg_se:.5},{cx:.5},{cx_se:.5},{cos_mean:.5},{cg_ref:.5},{cx_ref:.5},{rg:.4},{rx:.4},{:.3},{:.3},{:.4},{:.4},{:.4},{bias},{secs:.4}\n",
                    config.env,
                    v.name,
                    batches.len(),
                    diag[0],
                    diag[1],
                    diag[2],
                    diag[3],
                    diag[4]
                );
                eprint!("{line}");
                csv.push_str(&line);
                points.push((iteration, v.name.clone(), size, cg_ref, cg_ref_se));
                // keep what is done if a later checkpoint fails
                std::fs::write(&cli.out, &csv)?;
            }
        }
        eprintln!(
            "gradient-quality: iteration {iteration} done in {:.0} s",
            start.elapsed().as_secs_f64()
        );
        let fig = Figure {
            title: format!(
                "{} at iteration {iteration}: cos(g, {}'s mean over {} independent batches)",
                config.env, variants[0].name, cli.reference_batches
            ),
            x_label: "batch size (environment steps)".into(),
            y_label: "cosine of one batch's gradient to the reference".into(),
            series: variants
                .iter()
                .map(|v| {
                    let pts: Vec<&(u64, String, usize, f64, f64)> = points
                        .iter()
                        .filter(|p| p.0 == iteration && p.1 == v.name)
                        .collect();
                    Series {
                        name: v.name.clone(),
                        points: pts.iter().map(|p| (p.2 as f64, p.3)).collect(),
                        band: pts
                            .iter()
                            .map(|p| (p.2 as f64, p.3 - 2.0 * p.4, p.3 + 2.0 * p.4))
                            .collect(),
                        ..Series::default()
                    }
                })
                .collect(),
            threshold: None,
        };
        let stem = cli.out.with_extension("");
        let png = PathBuf::from(format!("{}-iter{iteration}.png", stem.display()));
        draw_png(&png, &fig)?;
    }
    std::fs::write(&cli.out, &csv)?;
    eprintln!("wrote {}", cli.out.display());
    Ok(())
}
