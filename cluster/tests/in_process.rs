//! The in-process trainer, run for real with a tiny budget.

use std::path::Path;
use tokio_util::sync::CancellationToken;

use mscv_cluster::local;
use mscv_learner::checkpoint::RunDirMode;
use mscv_learner::{AlgoKind, TrainConfig};

fn tiny(algo: AlgoKind, dir: &Path) -> TrainConfig {
    let mut c = TrainConfig {
        env: "Hopper-v5".into(),
        algo,
        seed: 11,
        iterations: 3,
        batch_steps: 600,
        run_dir: Some(dir.to_path_buf()),
        checkpoint_every: 1,
        eval_every: 3,
        eval_episodes: 1,
        ..TrainConfig::default()
    };
    c.collect.num_envs = 3;
    c.collect.threads = 2;
    c.collect.segment_len = 64;
    // 5 model and 5 value updates per 600-step batch
    c.model_trainer.model_updates_per_1k_steps = 8.4;
    c.model_trainer.value_updates_per_1k_steps = 8.4;
    c.model_trainer.replay_capacity_batches = 17;
    c.algorithm.model.hidden = vec![32, 32];
    c.algorithm.model.pretrain_steps = 10;
    c.algorithm.model.minibatch = 64;
    c.algorithm.value.minibatch = 64;
    c
}

/// A folder of the test's own (removed with everything in it when the guard drops, also when
/// the test fails) and the run directory `name` in it, not yet created.
fn tempdir(name: &str) -> (tempfile::TempDir, std::path::PathBuf) {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path().join(name);
    (tmp, d)
}

/// Every column but the wall-clock timings.
fn curve(dir: &Path) -> Vec<Vec<String>> {
    let mut r = csv::Reader::from_path(dir.join("metrics.csv")).unwrap();
    let header: Vec<String> = r.headers().unwrap().iter().map(str::to_string).collect();
    r.records()
        .map(|rec| {
            rec.unwrap()
                .iter()
                .zip(&header)
                .filter(|(_, h)| !h.starts_with("time/"))
                .map(|(v, _)| v.to_string())
                .collect()
        })
        .collect()
}

#[test]
fn the_same_seed_gives_the_same_learning_curve() {
    let stop = CancellationToken::new();
    let ((_ta, a), (_tb, b)) = (tempdir("det-a"), tempdir("det-b"));
    local::run(&tiny(AlgoKind::Mscv, &a), RunDirMode::Fresh, &stop, false).unwrap();
    local::run(&tiny(AlgoKind::Mscv, &b), RunDirMode::Fresh, &stop, false).unwrap();
    let (ca, cb) = (curve(&a), curve(&b));
    assert_eq!(ca.len(), 3);
    assert_eq!(ca, cb);
    for f in [
        "summary.json",
        "learning_curve.png",
        "config.toml",
        "checkpoints/LATEST",
    ] {
        assert!(a.join(f).exists(), "{f} missing");
    }
    let (_tc, c) = tempdir("det-c");
    let mut other = tiny(AlgoKind::Mscv, &c);
    other.seed = 12;
    local::run(&other, RunDirMode::Fresh, &stop, false).unwrap();
    assert_ne!(
        curve(other.run_dir.as_ref().unwrap()),
        ca,
        "another seed, another curve"
    );
}

#[test]
fn a_resumed_run_continues_from_the_checkpoints_iteration() {
    let stop = CancellationToken::new();
    let (_tmp, d) = tempdir("resume");
    let mut c = tiny(AlgoKind::Trpo, &d);
    c.iterations = 2;
    local::run(&c, RunDirMode::Fresh, &stop, false).unwrap();
    c.iterations = 3;
    let report = local::run(&c, RunDirMode::Resume, &stop, false).unwrap();
    assert_eq!(report.iterations, 3);
    let steps: Vec<String> = curve(&d).iter().map(|r| r[0].clone()).collect();
    assert_eq!(
        steps,
        vec!["1", "2", "3"],
        "the csv continues after a resume"
    );
    // a run killed after logging iteration 4 but before checkpointing it: the resumed run
    // logs 4 again, and the csv must hold it once
    let csv = d.join("metrics.csv");
    let text = std::fs::read_to_string(&csv).unwrap();
    let last = text.lines().last().unwrap().to_string();
    let orphan = last.replacen("3,", "4,", 1);
    std::fs::write(&csv, format!("{text}{orphan}\n")).unwrap();
    c.iterations = 4;
    local::run(&c, RunDirMode::Resume, &stop, false).unwrap();
    let steps: Vec<String> = curve(&d).iter().map(|r| r[0].clone()).collect();
    assert_eq!(steps, vec!["1", "2", "3", "4"], "each iteration once");
}

#[test]
fn a_bad_config_is_refused_with_the_field_named() {
    let stop = CancellationToken::new();
    let (_tmp, d) = tempdir("bad");
    let mut c = tiny(AlgoKind::Mscv, &d);
    c.batch_steps = 0;
    let e = local::run(&c, RunDirMode::Fresh, &stop, false)
        .unwrap_err()
        .to_string();
    assert!(e.contains("batch_steps"), "{e}");
}

fn steps(d: &Path) -> Vec<String> {
    curve(d).iter().map(|r| r[0].clone()).collect()
}

/// Every scalar step of the run directory's TensorBoard files, sorted.
fn event_steps(d: &Path) -> Vec<i64> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(d).unwrap() {
        let p = e.unwrap().path();
        if p.to_string_lossy().contains("tfevents") {
            out.extend(
                mscv_metrics::tfevents::read_events(&p)
                    .unwrap()
                    .into_iter()
                    .filter(|e| e.summary.is_some())
                    .map(|e| e.step),
            );
        }
    }
    out.sort();
    out
}

#[test]
fn checkpoints_never_lose_history() {
    let stop = CancellationToken::new();
    let (_tmp, d) = tempdir("history");
    let mut c = tiny(AlgoKind::Trpo, &d);
    c.eval_every = 0;
    local::run(&c, RunDirMode::Fresh, &stop, false).unwrap();
    let ckpt = d.join("checkpoints");

    // a fresh start over a run is refused, naming the way out, and touches nothing
    let before = std::fs::read(d.join("metrics.csv")).unwrap();
    let e = local::run(&c, RunDirMode::Fresh, &stop, false)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("--resume") && e.contains("--restart"),
        "the refusal names both ways on: {e}"
    );
    assert_eq!(std::fs::read(d.join("metrics.csv")).unwrap(), before);
    assert!(ckpt.join("iter-000003").is_dir());

    // LATEST lost, the newest checkpoint torn, a dead writer's temp left behind: the resume
    // takes iteration 2, says so, sets 3 aside and logs 3 and 4 again, each once
    std::fs::remove_file(ckpt.join("LATEST")).unwrap();
    std::fs::write(ckpt.join("iter-000003/learner.safetensors"), b"torn").unwrap();
    let dead = ckpt.join(".iter-000009.tmp4194000");
    std::fs::create_dir_all(&dead).unwrap();
    c.iterations = 4;
    let report = local::run(&c, RunDirMode::Resume, &stop, false).unwrap();
    assert_eq!(report.iterations, 4);
    assert_eq!(steps(&d), ["1", "2", "3", "4"], "each iteration once");
    assert_eq!(
        event_steps(&d),
        [1, 2, 3, 4],
        "each step once in TensorBoard"
    );
    assert!(!dead.exists(), "a dead writer's temp directory is removed");
    assert!(
        ckpt.join("broken-iter-000003").is_dir(),
        "kept for inspection"
    );
    assert_eq!(
        std::fs::read_to_string(ckpt.join("LATEST")).unwrap(),
        "iter-000004"
    );

    // every checkpoint broken: an error naming each, not a silent fresh start
    for it in ["iter-000002", "iter-000003", "iter-000004"] {
        if ckpt.join(it).exists() {
            std::fs::write(ckpt.join(it).join("state.json"), b"{").unwrap();
        }
    }
    let e = local::run(&c, RunDirMode::Resume, &stop, false)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("no usable checkpoint") && e.contains("iter-000004"),
        "{e}"
    );
    assert_eq!(steps(&d), ["1", "2", "3", "4"], "the refusal keeps the csv");

    // --restart moves the old run aside and starts at 1
    c.iterations = 1;
    local::run(&c, RunDirMode::Restart, &stop, false).unwrap();
    assert_eq!(steps(&d), ["1"]);
    let parent = d.parent().unwrap();
    let name = d.file_name().unwrap().to_string_lossy().into_owned();
    let aside: Vec<_> = std::fs::read_dir(parent)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| {
            p.file_name()
                .unwrap()
                .to_string_lossy()
                .starts_with(&format!("{name}.replaced-"))
        })
        .collect();
    assert_eq!(aside.len(), 1, "{aside:?}");
    assert_eq!(
        steps(&aside[0]),
        ["1", "2", "3", "4"],
        "the old run is intact"
    );
}

#[test]
fn the_wiring_comparison_options_change_what_they_say() {
    let stop = CancellationToken::new();
    let (_tp, plain) = tempdir("plain");
    let mut c = tiny(AlgoKind::Mscv, &plain);
    c.iterations = 3;
    c.eval_every = 0;
    local::run(&c, RunDirMode::Fresh, &stop, false).unwrap();

    // surplus steps are collected for the model trainer only: the learner's batch, and the
    // env_steps column that counts the batches' steps in both wirings, stay batch_steps
    let (_ts, surplus) = tempdir("surplus");
    let mut s = c.clone();
    s.run_dir = Some(surplus.clone());
    s.collect.surplus_steps = 300;
    local::run(&s, RunDirMode::Fresh, &stop, false).unwrap();
    assert_eq!(
        column(&surplus, "charts/env_steps"),
        vec!["600", "1200", "1800"]
    );
    assert_ne!(
        column(&surplus, "losses/model"),
        column(&plain, "losses/model"),
        "the model trains on the surplus too"
    );

    // training with the new policy before its batch: the same collection, another model
    let (_tb, before) = tempdir("before");
    let mut b = c.clone();
    b.run_dir = Some(before.clone());
    b.model_trainer.updates_before_batch = 4;
    local::run(&b, RunDirMode::Fresh, &stop, false).unwrap();
    assert_eq!(
        column(&before, "charts/env_steps"),
        column(&plain, "charts/env_steps")
    );
    let (m0, m1) = (
        column(&plain, "losses/model"),
        column(&before, "losses/model"),
    );
    assert_eq!(
        m0[0], m1[0],
        "iteration 1 has no policy to train ahead with"
    );
    assert_ne!(m0[1..], m1[1..], "later iterations train ahead");
    // ahead on a thread of its own, while the actor collects: the same curve every time
    let (_tb2, again) = tempdir("before-again");
    let mut b2 = b.clone();
    b2.run_dir = Some(again.clone());
    local::run(&b2, RunDirMode::Fresh, &stop, false).unwrap();
    assert_eq!(
        curve(&again),
        curve(&before),
        "overlapped, yet deterministic"
    );

    // a budget that follows the need: at most the fixed budget (50 here), at least the floor,
    // fewer wherever the model stopped improving on the batch's held-out windows
    let (_tn, need) = tempdir("need");
    let mut n = c.clone();
    n.run_dir = Some(need.clone());
    n.model_trainer.model_updates_per_1k_steps = 83.4;
    n.model_trainer.until_converged = Some(mscv_replay::Convergence {
        min_updates: 6,
        check_every: 2,
        patience: 2,
        tolerance: 0.5,
        holdout_windows: 32,
    });
    local::run(&n, RunDirMode::Fresh, &stop, false).unwrap();
    let used: Vec<u64> = column(&need, "model/updates_since_batch")
        .iter()
        .map(|u| u.parse::<f64>().unwrap() as u64)
        .collect();
    assert!(
        used.iter().all(|u| (6..=50).contains(u)) && used.iter().any(|&u| u < 50),
        "updates per batch {used:?}: within [6, 50], under the cap somewhere"
    );
}

fn column(dir: &Path, name: &str) -> Vec<String> {
    let mut r = csv::Reader::from_path(dir.join("metrics.csv")).unwrap();
    let col = r.headers().unwrap().iter().position(|h| h == name).unwrap();
    r.records().map(|x| x.unwrap()[col].to_string()).collect()
}
