//! Times one MSCV and one TRPO learner iteration on a synthetic 5000-step batch with
//! Hopper's shapes (obs 11, act 3), phase by phase, and writes a markdown table.
//!
//! `cargo run --release -p mscv-harness --bin learner-bench -- [--reps N] [--out PATH]`
//! (default out: docs/bench-learner.md of the workspace).

use std::time::Instant;

use candle_core::{DType, Tensor};
use mscv_algo::data::{synthetic_batch, transitions_from_batch, windows_from_batch};
use mscv_algo::dense::{GemmReplay, record_gemms};
use mscv_algo::fisher::Fisher;
use mscv_algo::mscv::{self, ControlVariate};
use mscv_algo::nets::DEVICE;
use mscv_algo::reference::{CandleModelTrainer, CandleValueTrainer};
use mscv_algo::{
    Algo, AlgoConfig, IterationStats, Learner, ModelTrainer, PolicyInference, ValueTrainer,
};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

const OBS: usize = 11;
const ACT: usize = 3;
const STEPS: usize = 5000;

/// The fastest run: on a shared machine every other number measures the neighbours too.
fn fastest(v: Vec<f64>) -> f64 {
    v.into_iter().fold(f64::INFINITY, f64::min)
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

fn time_ms(reps: usize, mut f: impl FnMut()) -> f64 {
    f();
    fastest(
        (0..reps)
            .map(|_| {
                let s = Instant::now();
                f();
                s.elapsed().as_secs_f64() * 1e3
            })
            .collect(),
    )
}

/// This core's f32 multiply-add peak, measured, in GMAC/s: twelve independent FMA chains on
/// registers (more than the ports times the latency, so every port stays busy), no memory
/// traffic, the fastest of five. The ceiling the training kernels' products are read against.
fn fma_peak_gmacs() -> f64 {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the feature was detected above
            return (0..5)
                .map(|_| unsafe { fma_chains_avx512() })
                .fold(0.0, f64::max);
        }
    }
    f64::NAN
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn fma_chains_avx512() -> f64 {
    use std::arch::x86_64::*;
    const CHAINS: usize = 12;
    const ITERS: u64 = 10_000_000;
    let a = _mm512_set1_ps(0.999_999);
    let b = _mm512_set1_ps(1e-7);
    let mut acc = [_mm512_set1_ps(1.0); CHAINS];
    let start = std::time::Instant::now();
    for _ in 0..ITERS {
        for x in acc.iter_mut() {
            *x = _mm512_fmadd_ps(*x, a, b);
        }
    }
    let secs = start.elapsed().as_secs_f64();
    let sum: f32 = acc.iter().map(|x| _mm512_reduce_add_ps(*x)).sum();
    std::hint::black_box(sum);
    (ITERS * CHAINS as u64 * 16) as f64 / secs / 1e9
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let mut reps = 15;
    let mut out = concat!(env!("CARGO_MANIFEST_DIR"), "/../docs/bench-learner.md").to_string();
    let mut i = 1;
    while i < args.len() {
        match args[i].as_str() {
            "--reps" => reps = args[i + 1].parse()?,
            "--out" => out = args[i + 1].clone(),
            other => return Err(format!("unknown argument {other}").into()),
        }
        i += 2;
    }

    let load_at_start = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    let cfg = AlgoConfig::default();
    let mut learner = Learner::new(cfg.clone(), OBS, ACT, 0)?;
    let mut batch = synthetic_batch(learner.policy(), 0, STEPS, 7)?;
    let mut models = ModelTrainer::new(&cfg, OBS, ACT, DType::F32, 1)?;
    let mut values = ValueTrainer::new(&cfg, OBS, DType::F32, 2)?;
    // a model and value that have seen the data, so the covariance test is not degenerate
    let windows = windows_from_batch(&batch, cfg.model.window);
    models.pretrain(&windows, 200, cfg.model.minibatch)?;
    values.fit_on_policy(&batch)?;

    let mut stats = |algo: Algo,
                     learner: &mut Learner|
     -> Result<Vec<IterationStats>, Box<dyn std::error::Error>> {
        let mut all = Vec::new();
        for _ in 0..reps + 1 {
            batch.policy_version = learner.version();
            all.push(learner.update(&batch, models.model(), values.value(), algo)?);
        }
        all.remove(0); // warm-up
        Ok(all)
    };
    let mscv_stats = stats(Algo::Mscv, &mut learner)?;
    let trpo_stats = stats(Algo::Trpo, &mut learner)?;
    batch.policy_version = learner.version();

    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let (est, objective) = mscv::estimate(
        &cfg,
        learner.policy(),
        &batch,
        ControlVariate::Model(models.model()),
        values.value(),
        &mut rng,
        false,
    )?;

    // one Fisher-vector product, on the default subsample and on the whole batch
    let obs_n = objective.prepared().obs_n.clone();
    let count = (STEPS as f64 * cfg.trpo.fisher_fraction).ceil() as usize;
    let idx: Vec<u32> = (0..count).map(|i| (i * STEPS / count) as u32).collect();
    let sub = obs_n.index_select(&Tensor::from_vec(idx, count, &DEVICE)?, 0)?;
    let v: Vec<f64> = (0..learner.policy().num_params())
        .map(|i| ((i * 7) % 13) as f64 * 0.01)
        .collect();
    let f_sub = Fisher::new(learner.policy(), &sub)?;
    let fvp_sub = time_ms(reps * 5, || {
        f_sub.product(&v).unwrap();
    });
    let f_all = Fisher::new(learner.policy(), &obs_n)?;
    let fvp_all = time_ms(reps * 5, || {
        f_all.product(&v).unwrap();
    });
    let params = learner.policy().detached()?;
    let trial = time_ms(reps, || {
        objective.surrogate(&params).unwrap();
        objective.kl(&params).unwrap();
    });

    // the actors' inference path
    let mut inf = PolicyInference::new(&learner.snapshot()?)?;
    let mut a = [0f32; ACT];
    let mut eps = [0f32; ACT];
    let mut prng = ChaCha8Rng::seed_from_u64(5);
    let obs = &batch.obs[..OBS];
    let n_act = 20_000;
    let act_us = time_ms(3, || {
        for _ in 0..n_act {
            std::hint::black_box(inf.sample(obs, &mut prng, &mut a, &mut eps));
        }
    }) * 1e3
        / n_act as f64;

    // the other trainers
    let mut wb = windows.clone();
    let keep = cfg.model.minibatch;
    wb.obs.truncate(keep * (wb.k + 1) * OBS);
    wb.actions.truncate(keep * wb.k * ACT);
    wb.rewards.truncate(keep * wb.k);
    let model_step = time_ms(reps, || {
        models.train_step(&wb).unwrap();
    });
    let mut tb = transitions_from_batch(&batch);
    let keep = cfg.value.minibatch;
    tb.obs.truncate(keep * OBS);
    tb.next_obs.truncate(keep * OBS);
    tb.actions.truncate(keep * ACT);
    tb.rewards.truncate(keep);
    tb.logp.truncate(keep);
    tb.terminated.truncate(keep);
    tb.policy_version.truncate(keep);
    let density = mscv_algo::policy::PolicyDensity::from_policy(learner.policy())?;
    let value_step = time_ms(reps, || {
        values.train_step(&tb, &density).unwrap();
    });
    let value_fit = time_ms(reps.min(3), || {
        values.fit_on_policy(&batch).unwrap();
    });

    // the training kernels, step by step: dense, candle, and the products alone
    let mut kernel_rows = Vec::new();
    {
        let mut kernel = |name: String,
                          dense: &mut dyn FnMut(),
                          candle: &mut dyn FnMut(),
                          per: f64,
                          candle_reps: usize| {
            let d = time_ms(reps * 3, &mut *dense) / per;
            let c = time_ms(candle_reps, &mut *candle) / per;
            let ((), calls) = record_gemms(&mut *dense);
            let mut replay = GemmReplay::new(calls);
            let macs = replay.macs() as f64 / per;
            let b = time_ms(reps * 3, || replay.run()) / per;
            kernel_rows.push((name, d, c, b, macs));
        };
        let mut dv = ValueTrainer::from_value(&cfg, values.value().clone(), 9)?;
        let mut cv = CandleValueTrainer::from_value(&cfg, values.value(), DType::F32)?;
        kernel(
            format!("value off-policy step, {} transitions", tb.count()),
            &mut || {
                dv.train_step(&tb, &density).unwrap();
            },
            &mut || {
                cv.train_step(&tb, learner.policy()).unwrap();
            },
            1.0,
            reps,
        );
        let steps =
            (cfg.value.onpolicy_epochs * STEPS.div_ceil(cfg.value.onpolicy_minibatch)) as f64;
        let mut dv = ValueTrainer::from_value(&cfg, values.value().clone(), 9)?;
        let mut cv = CandleValueTrainer::from_value(&cfg, values.value(), DType::F32)?;
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        kernel(
            format!(
                "value on-policy step, {} rows (TRPO's fit: {} epochs over {STEPS} steps)",
                cfg.value.onpolicy_minibatch, cfg.value.onpolicy_epochs
            ),
            &mut || {
                dv.fit_on_policy(&batch).unwrap();
            },
            &mut || {
                cv.fit_on_policy(&batch, cfg.gae_lambda, &mut rng).unwrap();
            },
            steps,
            reps.min(3),
        );
        let mut dm = ModelTrainer::from_model(&cfg, models.model().clone(), 9)?;
        let mut cm = CandleModelTrainer::from_model(&cfg, models.model(), DType::F32)?;
        kernel(
            format!(
                "model step, {} windows of K = {} (D and R, 2x{})",
                wb.count(),
                wb.k,
                cfg.model.hidden[0]
            ),
            &mut || {
                dm.train_step(&wb).unwrap();
            },
            &mut || {
                cm.train_step(&wb).unwrap();
            },
            1.0,
            reps,
        );
    }

    let best = |f: &dyn Fn(&IterationStats) -> f64, s: &[IterationStats]| {
        fastest(s.iter().map(f).collect()) * 1e3
    };
    let m = &mscv_stats;
    let t = &trpo_stats;
    let mut rows: Vec<(String, String, String)> = Vec::new();
    let mut row = |name: &str, mscv: f64, trpo: Option<f64>| {
        rows.push((
            name.to_string(),
            format!("{mscv:.1}"),
            trpo.map(|x| format!("{x:.1}"))
                .unwrap_or_else(|| "-".into()),
        ));
    };
    row(
        "advantages (V over batch, GAE)",
        best(&|s| s.timings.advantages, m),
        Some(best(&|s| s.timings.advantages, t)),
    );
    row(
        "policy forward + log-density",
        best(&|s| s.timings.policy_forward, m),
        Some(best(&|s| s.timings.policy_forward, t)),
    );
    for j in 0..cfg.mscv.k_max {
        row(
            &format!(
                "embedding step {} (model + reward + V + next action)",
                j + 1
            ),
            best(&|s| s.timings.embedding_steps[j], m),
            None,
        );
    }
    row(
        "Q-bar^(k), A-bar^(k) for every k, covariance test",
        best(&|s| s.timings.selection, m),
        None,
    );
    row(
        "G1 + G2: one backward pass, total",
        best(&|s| s.timings.gradient, m),
        Some(best(&|s| s.timings.gradient, t)),
    );
    row(
        "  of which G2's BPTT through the embedding to a'_t",
        best(&|s| s.timings.bptt, m),
        None,
    );
    row(
        "  of which G1's signal term and the policy adjoint to theta",
        best(&|s| s.timings.gradient - s.timings.bptt, m),
        Some(best(&|s| s.timings.gradient - s.timings.bptt, t)),
    );
    row(
        &format!(
            "Fisher setup + CG ({} iterations) + curvature",
            cfg.trpo.cg_iters
        ),
        best(&|s| s.timings.fisher_cg, m),
        Some(best(&|s| s.timings.fisher_cg, t)),
    );
    row(
        "line search (all trials)",
        best(&|s| s.timings.line_search, m),
        Some(best(&|s| s.timings.line_search, t)),
    );
    row(
        "**total iteration**",
        best(&|s| s.timings.total, m),
        Some(best(&|s| s.timings.total, t)),
    );

    let trials =
        |s: &[IterationStats]| median(s.iter().map(|x| x.line_search_steps as f64).collect());
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|c| {
            c.lines()
                .find(|l| l.starts_with("model name"))
                .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
        })
        .unwrap_or_else(|| "unknown".into());
    let mut md = String::new();
    md.push_str("# Learner benchmark\n\n");
    md.push_str(
        "One policy update on a synthetic 5000-step batch with Hopper's shapes (obs 11, act 3), ",
    );
    md.push_str("default config: policy and value 64-64 tanh, model 2x200 ReLU, k_max = 2, ");
    md.push_str(&format!(
        "Fisher on {:.0}% of the batch, CG {} iterations. Each number is the fastest of {reps} runs after one warm-up (the machine is shared: slower runs measure the neighbours), milliseconds.\n\n",
        cfg.trpo.fisher_fraction * 100.0,
        cfg.trpo.cg_iters
    ));
    md.push_str(&format!(
        "```\ncargo run{} -p mscv-harness --bin learner-bench\n```\n\n",
        // the dev profile is optimized too, so the report must say which one ran
        if cfg!(debug_assertions) {
            ""
        } else {
            " --release"
        }
    ));
    md.push_str(
        "The goal: one learner iteration in no more time than collecting the 5000 Hopper steps it \
         consumes (~0.3 s on one core). `RAYON_NUM_THREADS=1` runs it on one core. The learner's \
         hot path has no autodiff graph: the embedding runs on frozen networks, G2's BPTT and \
         the policy adjoint are hand-written passes, the Fisher uses exact tangents.\n\n",
    );
    md.push_str(&format!(
        "Machine: {cpu}, {} candle CPU threads, {} cores visible; load average {} when the \
         run started (other builds share the machine).\n\n",
        candle_core::utils::get_num_threads(),
        std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(0),
        load_at_start.split_whitespace().next().unwrap_or("?")
    ));
    md.push_str("| phase | MSCV (ms) | TRPO (ms) |\n|---|---:|---:|\n");
    for (a, b, c) in &rows {
        md.push_str(&format!("| {a} | {b} | {c} |\n"));
    }
    md.push_str(&format!(
        "\nLine-search trials per iteration (median): MSCV {}, TRPO {}; each MSCV trial \
         (surrogate with the imagined rollout + KL) costs {trial:.1} ms.\n\n",
        trials(m),
        trials(t)
    ));
    md.push_str("| component | time |\n|---|---:|\n");
    md.push_str(&format!(
        "| one Fisher-vector product, {count} rows (the subsample) | {fvp_sub:.2} ms |\n"
    ));
    md.push_str(&format!(
        "| one Fisher-vector product, {STEPS} rows (whole batch) | {fvp_all:.2} ms |\n"
    ));
    md.push_str(&format!(
        "| `PolicyInference::sample`, one observation (actors) | {act_us:.2} us |\n"
    ));
    md.push_str(&format!(
        "| model train step, {} windows of K = {} | {model_step:.1} ms |\n",
        cfg.model.minibatch, cfg.model.window
    ));
    md.push_str(&format!(
        "| value off-policy step, {} transitions | {value_step:.1} ms |\n",
        cfg.value.minibatch
    ));
    md.push_str(&format!(
        "| value on-policy fit (TRPO baseline), {STEPS} steps, {} epochs of minibatch {} | {value_fit:.0} ms |\n",
        cfg.value.onpolicy_epochs, cfg.value.onpolicy_minibatch
    ));
    md.push_str(
        "\n## The small networks' training steps\n\nEach step as the trainers run it (dense \
         kernels, one thread), as the candle path ran it before them (`mscv_algo::reference`, \
         candle's own threads), and the bound: the same step's matrix products alone, \
         replayed back to back with the same gemm (recorded from the dense step). \
         Milliseconds per step.\n\n",
    );
    let peak = fma_peak_gmacs();
    md.push_str("| step | dense | candle | gemm bound | dense vs candle | dense / bound | GMAC/s (dense) | GMAC/s (products alone) | products / FMA peak |\n|---|---:|---:|---:|---:|---:|---:|---:|---:|\n");
    for (name, d, c, b, macs) in &kernel_rows {
        let alone = macs / (b * 1e-3) / 1e9;
        md.push_str(&format!(
            "| {name} | {d:.3} | {c:.3} | {b:.3} | {:.1}x faster | {:.2} | {:.1} | {alone:.1} | {:.0} % |\n",
            c / d,
            d / b,
            macs / (d * 1e-3) / 1e9,
            100.0 * alone / peak
        ));
    }
    md.push_str(&format!(
        "\nThis core's f32 FMA peak, measured in the same run (twelve independent AVX-512 FMA \
         chains on registers, fastest of five): {peak:.1} GMAC/s. \"products / FMA peak\" is \
         what the step's matrix products reach of it, replayed alone.\n"
    ));
    md.push_str(&format!(
        "\nLast MSCV iteration: k = {}, eta = {}, corr(A^, A-bar^(k)) = {:?}, Var(A^ - eta A-bar)/Var(A^) = {:.3}; \
         |g| = {:.3e}.\n",
        est.selection.k,
        est.selection.eta,
        est.selection.corr.iter().map(|c| (c * 1000.0).round() / 1000.0).collect::<Vec<_>>(),
        est.var_ratio,
        est.g.iter().map(|x| x * x).sum::<f64>().sqrt()
    ));
    std::fs::write(&out, &md)?;
    print!("{md}");
    eprintln!("wrote {out}");
    Ok(())
}
