//! `table1 --list` and `table1 --index` with the real binary and its `learner` sibling: the
//! list numbers the grid, an index past it is refused, the index comes from `--index`,
//! `JOB_COMPLETION_INDEX` or a swarm slot, exactly that run runs, a stopped run exits non-zero
//! and resumes from its checkpoint when started again, a finished one is skipped, and
//! `--report-only` assembles the table from the runs.
//!
//! The learner must be built beside table1: `cargo test --workspace` builds both.

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::Duration;

use mscv_test_kit::wait_until;

fn table1() -> Command {
    let exe = PathBuf::from(env!("CARGO_BIN_EXE_table1"));
    let learner = exe.with_file_name("learner");
    assert!(
        learner.is_file(),
        "{} is missing: build it too (cargo test --workspace, or cargo build --bin learner)",
        learner.display()
    );
    let mut c = Command::new(exe);
    for var in [
        "TABLE1_INDEX",
        "TABLE1_INDEX_BASE",
        "TABLE1_SWARM_SLOT",
        "TABLE1_SWARM_NODE",
        "JOB_COMPLETION_INDEX",
    ] {
        c.env_remove(var);
    }
    c.env("NO_COLOR", "1").env("RUST_BACKTRACE", "0");
    c
}

/// A fresh output folder with a config small enough for two cores (a tiny model, one env, so
/// that each 1000-step batch finishes an episode of Swimmer); removed when the guard drops, also
/// when the test fails. It outlives the table1 processes each test starts and restarts in it.
fn out_dir(name: &str) -> (tempfile::TempDir, PathBuf) {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path().join(name);
    std::fs::create_dir_all(&d).unwrap();
    std::fs::write(
        d.join("tiny.toml"),
        "[collect]\nnum_envs = 1\n\n[algorithm.model]\nhidden = [32, 32]\npretrain_steps = 50\n\
         minibatch = 64\n\n[algorithm.value]\nminibatch = 64\n",
    )
    .unwrap();
    (tmp, d)
}

/// The grid arguments of every call: Swimmer, MSCV and TRPO, seeds 0 and 1.
fn grid_args(out: &Path, budget: usize) -> Vec<String> {
    vec![
        "--tasks=Swimmer-v5".into(),
        "--algos=mscv,trpo".into(),
        "--seeds=0,1".into(),
        format!("--budget={budget}"),
        "--batch-steps=1000".into(),
        "--eval-every=0".into(),
        format!("--config={}", out.join("tiny.toml").display()),
        format!("--out={}", out.display()),
    ]
}

fn output(c: &mut Command) -> Output {
    c.output().expect("table1 runs")
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn runs(out: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(out.join("runs"))
        .into_iter()
        .flatten()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    v
}

fn steps(dir: &Path) -> Vec<u64> {
    std::fs::read_to_string(dir.join("metrics.csv"))
        .unwrap_or_default()
        .lines()
        .skip(1)
        .filter_map(|l| l.split(',').next()?.parse().ok())
        .collect()
}

#[test]
fn list_numbers_the_grid_and_index_runs_exactly_that_run() {
    let (_tmp, out) = out_dir("index");
    let args = grid_args(&out, 2);

    let list = output(table1().args(&args).arg("--list"));
    assert!(list.status.success(), "{}", stderr(&list));
    let text = String::from_utf8_lossy(&list.stdout).into_owned();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 4, "{text}");
    let expect = [("mscv", 0), ("trpo", 0), ("mscv", 1), ("trpo", 1)];
    for (i, (line, (algo, seed))) in lines.iter().zip(expect).enumerate() {
        let dir = out.join(format!("runs/Swimmer-v5-{algo}-s{seed}"));
        let want = format!("{i}\tSwimmer-v5\t{algo}\t{seed}\t{}", dir.display());
        assert_eq!(*line, want, "{text}");
    }
    assert!(runs(&out).is_empty(), "--list ran something");

    let past = output(table1().args(&args).arg("--index=4"));
    assert!(!past.status.success());
    assert!(
        stderr(&past).contains("run index 4 is out of range: this grid has 4 runs"),
        "{}",
        stderr(&past)
    );
    let bad_slot = output(
        table1()
            .args(&args)
            .env("TABLE1_SWARM_SLOT", "{{.Task.Slot}}"),
    );
    assert!(!bad_slot.status.success());
    assert!(stderr(&bad_slot).contains("TABLE1_SWARM_SLOT"));
    assert!(runs(&out).is_empty(), "a refused index ran something");

    // Kubernetes' variable: index 1 only
    let k8s = output(table1().args(&args).env("JOB_COMPLETION_INDEX", "1"));
    assert!(k8s.status.success(), "{}", stderr(&k8s));
    assert_eq!(runs(&out), ["Swimmer-v5-trpo-s0"]);
    let dir = out.join("runs/Swimmer-v5-trpo-s0");
    assert_eq!(steps(&dir), [1, 2]);
    assert!(dir.join("summary.json").is_file());
    assert!(!out.join("table1.md").exists(), "one run wrote the table");

    // a swarm's slot 0 comes as the node's ID; --index-base for 1-based numbering
    let node = "idse9j8rjqzz15mt8tg7xbxlh";
    let swarm = output(
        table1()
            .args(&args)
            .env("TABLE1_SWARM_SLOT", node)
            .env("TABLE1_SWARM_NODE", node),
    );
    assert!(swarm.status.success(), "{}", stderr(&swarm));
    let based = output(table1().args(&args).args(["--index=4", "--index-base=1"]));
    assert!(based.status.success(), "{}", stderr(&based));
    assert_eq!(
        runs(&out),
        [
            "Swimmer-v5-mscv-s0",
            "Swimmer-v5-trpo-s0",
            "Swimmer-v5-trpo-s1"
        ]
    );

    // finished: skipped, and still a success
    let again = output(table1().args(&args).env("TABLE1_INDEX", "1"));
    assert!(again.status.success(), "{}", stderr(&again));
    assert!(
        stderr(&again).contains("already finished"),
        "{}",
        stderr(&again)
    );
    assert_eq!(steps(&dir), [1, 2]);

    let report = output(table1().args(&args).arg("--report-only"));
    assert!(report.status.success(), "{}", stderr(&report));
    let table = String::from_utf8_lossy(&report.stdout).into_owned();
    assert!(table.contains("| Swimmer-v5 | 90 | mscv | 0 |"), "{table}");
    assert!(
        table.contains("| Swimmer-v5 | 90 | trpo | 0, 1 |"),
        "{table}"
    );
    assert!(out.join("table1.md").is_file());
}

#[test]
fn a_stopped_run_exits_non_zero_and_resumes_when_started_again() {
    let (_tmp, out) = out_dir("resume");
    let args = grid_args(&out, 400);
    let dir = out.join("runs/Swimmer-v5-trpo-s0");
    let mut child = table1()
        .args(&args)
        .arg("--index=1")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    wait_until("a second iteration", Duration::from_secs(120), || {
        let done = steps(&dir).len() >= 2;
        assert!(
            done || child.try_wait().unwrap().is_none(),
            "table1 ended early"
        );
        done
    });
    // SAFETY: kill(2) on our own child's pid
    unsafe {
        libc::kill(child.id() as libc::pid_t, libc::SIGTERM);
    }
    let stopped = child.wait_with_output().unwrap();
    assert!(!stopped.status.success(), "a stopped run exited 0");
    assert!(
        stderr(&stopped).contains("unfinished"),
        "{}",
        stderr(&stopped)
    );
    let done = steps(&dir);
    let last = *done.last().unwrap();
    assert!((2..400).contains(&last), "{done:?}");
    assert!(dir.join("checkpoints/LATEST").is_file());

    // the same index with a budget just past the stop: resumed, not restarted
    let args = grid_args(&out, last as usize + 2);
    let resumed = output(table1().args(&args).arg("--index=1"));
    assert!(resumed.status.success(), "{}", stderr(&resumed));
    assert!(
        stderr(&resumed).contains("resuming from its checkpoint"),
        "{}",
        stderr(&resumed)
    );
    let all = steps(&dir);
    assert_eq!(all, (1..=last + 2).collect::<Vec<_>>());
}
