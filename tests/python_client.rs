//! The Python client (`clients/python`, installed into the project venv by `scripts/setup.sh`)
//! against a real learner: its committed gRPC stubs are current, it acts, reads the policy as
//! numpy and computes the same actions, follows WatchPolicy, reports the server's refusals, and
//! `python -m mscv_client.evaluate` runs the served policy in Gymnasium's own Hopper.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use mscv_tests::*;

fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("the tests crate sits in the workspace root")
        .to_path_buf()
}

/// The address the learner's log says its PolicyService serves on.
fn policy_address(stderr: &Path) -> Option<String> {
    let text = std::fs::read_to_string(stderr).ok()?;
    text.lines()
        .filter(|l| l.contains("mscv.v1.PolicyService"))
        .find_map(|l| l.split("addr=Some(").nth(1)?.split(')').next())
        .map(String::from)
}

#[test]
fn the_python_client_acts_reads_the_policy_and_evaluates_in_gymnasium() {
    let root = repo_root();
    let python = root.join(".deps/venv/bin/python");
    if !python.is_file() {
        eprintln!("skipped: no project venv (scripts/setup.sh without --no-python makes it)");
        return;
    }
    let stubs = Command::new(&python)
        .arg(root.join("clients/python/tests/check_stubs.py"))
        .output()
        .expect("python runs");
    assert!(
        stubs.status.success(),
        "{}{}",
        String::from_utf8_lossy(&stubs.stdout),
        String::from_utf8_lossy(&stubs.stderr)
    );

    let _one = one_cluster_at_a_time();
    let run = run_dir("python-client");
    let dir = run.path();
    // over TLS, as a client on another host would reach it
    let ca = dir.join("tls");
    let made = Command::new(root.join("scripts/make-test-ca.sh"))
        .arg(&ca)
        .output()
        .expect("make-test-ca.sh runs");
    assert!(
        made.status.success(),
        "{}",
        String::from_utf8_lossy(&made.stderr)
    );
    let (cert, key, ca_pem) = (
        ca.join("server.pem"),
        ca.join("server.key"),
        ca.join("ca.pem"),
    );
    let mut learner = start_learner_with_env(
        dir,
        &tiny_config("trpo", 100_000, 0),
        &["--actors", "1"],
        &[
            ("MSCV_TLS_CERT", cert.as_os_str()),
            ("MSCV_TLS_KEY", key.as_os_str()),
            ("MSCV_TLS_CA", ca_pem.as_os_str()),
        ],
    );
    let stderr = dir.join("learner.stderr");
    wait_until("the first update", Duration::from_secs(120), || {
        !metric_steps(dir).is_empty()
    });
    let addr = policy_address(&stderr).expect("the learner logs where it serves");
    let out = Command::new(&python)
        .arg(root.join("clients/python/tests/check_server.py"))
        .arg("--address")
        .arg(&addr)
        .arg("--ca")
        .arg(&ca_pem)
        .env_remove("MSCV_TLS_CA")
        .env_remove("MSCV_TLS_DOMAIN")
        .output()
        .expect("python runs");
    // SAFETY: kill(2) on our own child's pid; no memory is involved.
    unsafe {
        libc::kill(learner.id() as libc::pid_t, libc::SIGTERM);
    }
    let _ = wait_exit(&mut learner, dir, Duration::from_secs(60));
    assert!(
        out.status.success(),
        "{}{}\nlearner: {}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr),
        tail(&stderr)
    );
    eprintln!("{}", String::from_utf8_lossy(&out.stdout).trim());

    // the checkpoint the learner left, drawn on its task (headless, MuJoCo's EGL renderer)
    let gif = dir.join("policy.gif");
    let render = Command::new(&python)
        .current_dir(root.join("clients/python"))
        .env("PYTHONPATH", root.join("clients/python"))
        .args(["-m", "mscv_client.render", "--checkpoint"])
        .arg(dir.join("checkpoints"))
        .args([
            "--env",
            "Hopper-v5",
            "--max-steps",
            "40",
            "--every",
            "4",
            "--out",
        ])
        .arg(&gif)
        .output()
        .expect("python runs");
    let said = format!(
        "{}{}",
        String::from_utf8_lossy(&render.stdout),
        String::from_utf8_lossy(&render.stderr)
    );
    if !render.status.success() && (said.contains("EGL") || said.contains("OpenGL")) {
        eprintln!("render skipped: no offscreen OpenGL here: {said}");
    } else {
        assert!(render.status.success(), "{said}");
        let bytes = std::fs::read(&gif).expect("the GIF is written");
        assert!(bytes.starts_with(b"GIF89a"), "not a GIF");
        assert!(said.contains("frames"), "{said}");
    }
}
