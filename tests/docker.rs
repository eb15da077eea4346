//! `docker compose up` with the real images: build them with no registry, start the cluster,
//! wait for training, call `Act` from the host, kill an actor and start it again, take it all
//! down. Needs a Docker engine: where none answers it says so and passes, unless
//! `MSCV_REQUIRE_DOCKER` is set (`.ci/run` sets it); `MSCV_SKIP_DOCKER=1` skips it on purpose.
//! Any failing step panics with the containers' logs.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use mscv_proto::v1::ActRequest;
use mscv_tests::*;

const HOPPER_OBS: usize = 11;
const HOPPER_ACT: usize = 3;

/// `docker compose` (v2) where it exists, else the v1 `docker-compose`.
fn compose_program() -> Vec<String> {
    let v2 = Command::new("docker").args(["compose", "version"]).output();
    if v2.is_ok_and(|o| o.status.success()) {
        vec!["docker".into(), "compose".into()]
    } else {
        vec!["docker-compose".into()]
    }
}

/// One compose project of this test: its own name, image, port, token and config folder. Takes
/// everything down on drop, and prints the containers' logs first when the test is failing.
struct Cluster {
    program: Vec<String>,
    project: String,
    image: String,
    config_dir: PathBuf,
    token: String,
    /// The folder `config_dir` is in; dropped (removed) after the compose project is down.
    _run: tempfile::TempDir,
}

impl Cluster {
    fn compose(&self) -> Command {
        let mut c = Command::new(&self.program[0]);
        c.args(&self.program[1..])
            .arg("--project-name")
            .arg(&self.project)
            .arg("--file")
            .arg(repo_root().join("deploy/docker-compose.yml"))
            .env("MSCV_IMAGE", &self.image)
            .env("MSCV_CONFIG_DIR", &self.config_dir)
            // the engine picks a free host port when it publishes (no race); asked for below
            .env("MSCV_PORT", "0")
            .env("MSCV_METRICS_PORT", "0")
            .env("MSCV_TOKEN", &self.token)
            .env("MSCV_ENV", "Hopper-v5")
            .env("MSCV_ALGO", "mscv");
        c
    }

    fn compose_ok(&self, args: &[&str]) -> String {
        let out = run(self.compose().args(args));
        assert!(
            out.status.success(),
            "compose {args:?} failed: {}",
            text(&out)
        );
        String::from_utf8_lossy(&out.stdout).into_owned()
    }

    /// The host port the engine published the learner's `port` on.
    fn learner_port(&self, port: u16) -> u16 {
        let out = self.compose_ok(&["port", "learner", &port.to_string()]);
        out.trim()
            .rsplit(':')
            .next()
            .and_then(|p| p.parse().ok())
            .filter(|&p| p != 0)
            .unwrap_or_else(|| panic!("no published port for the learner's {port}: {out:?}"))
    }

    fn actor_containers(&self) -> Vec<String> {
        self.compose_ok(&["ps", "-q", "actor"])
            .lines()
            .map(str::trim)
            .filter(|l| !l.is_empty())
            .map(String::from)
            .collect()
    }

    fn logs(&self) -> String {
        text(&run(self.compose().args([
            "logs",
            "--no-color",
            "--tail",
            "150",
        ])))
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        if std::thread::panicking() {
            eprintln!("---- containers of {} ----\n{}", self.project, self.logs());
        }
        let down = run(self
            .compose()
            .args(["down", "--volumes", "--timeout", "10"]));
        if !down.status.success() {
            eprintln!("compose down failed: {}", text(&down));
        }
        let _ = run(Command::new("docker").args(["image", "rm", "--force", &self.image]));
        // the config folder goes with `_run`, dropped after this
    }
}

/// The compose files of `deploy/config`, shrunk so that iterations take seconds on two cores.
fn write_test_config(dir: &Path) {
    std::fs::create_dir_all(dir).unwrap();
    let files = [
        (
            "learner.toml",
            r#"seed = 5
iterations = 1000
batch_steps = 1000
checkpoint_every = 1
eval_every = 0

[collect]
num_envs = 4
threads = 1
segment_len = 100

[model_trainer]
model_updates_per_1k_steps = 20
value_updates_per_1k_steps = 100

[algorithm.model]
hidden = [32, 32]
pretrain_steps = 20
minibatch = 64

[algorithm.value]
minibatch = 64

[cluster]
actors = 0
replay_addr = "replay:50052"
model_addr = "model-trainer:50053"
"#,
        ),
        (
            "replay.toml",
            r#"listen = "0.0.0.0:50052"
run = "compose"
learner_addr = "learner:50051"
capacity_steps = 20000

[rate_limiter.min_size]
min_size = 1000
"#,
        ),
        (
            "model-trainer.toml",
            r#"listen = "0.0.0.0:50053"
learner = "learner:50051"
replay = "replay:50052"
min_model_updates = 20
value_steps_per_model_step = 5
publish_every = 20
min_replay_steps = 1000
checkpoint_dir = "/var/lib/mscv/model-trainer"
"#,
        ),
        (
            "actor.toml",
            r#"run = "compose"
learner_addr = "learner:50051"
num_envs = 4
threads = 1
segment_len = 100
log_interval_secs = 1
"#,
        ),
    ];
    for (name, body) in files {
        std::fs::write(dir.join(name), body).unwrap();
    }
}

/// Waits until the learner on `port` has completed `at_least` iterations (the test kit's wait,
/// with the last iteration seen in its failure message).
fn wait_for_iteration(rt: &tokio::runtime::Runtime, port: u16, at_least: u64, timeout: Duration) {
    let what = format!("the learner to complete {at_least} iterations");
    wait_for(&what, timeout, || {
        let last = learner_iteration(rt, port);
        if last.is_some_and(|i| i >= at_least) {
            Ok(())
        } else {
            Err(last)
        }
    });
}

fn container_running(id: &str) -> bool {
    let out = run(Command::new("docker").args(["inspect", "-f", "{{.State.Running}}", id]));
    String::from_utf8_lossy(&out.stdout).trim() == "true"
}

fn container_logs(id: &str) -> String {
    text(&run(Command::new("docker").args(["logs", id])))
}

#[test]
fn compose_cluster_trains_serves_act_and_survives_a_killed_actor() {
    if !docker_engine_or_skip() {
        return;
    }
    let id = std::process::id();
    let config_run = run_dir("docker");
    let config_dir = config_run.path().join("config");
    write_test_config(&config_dir);
    let cluster = Cluster {
        program: compose_program(),
        project: format!("mscvtest{id}"),
        image: format!("mscv-test:{id}"),
        config_dir,
        token: format!("docker-test-{id}"),
        _run: config_run,
    };

    // the images, from binaries this test run already built
    build_image(&cluster.image);

    cluster.compose_ok(&["up", "--detach"]);
    let port = cluster.learner_port(50051);
    let actors = cluster.actor_containers();
    assert_eq!(actors.len(), 2, "two actor containers: {actors:?}");

    let rt = runtime();
    wait_for_iteration(&rt, port, 3, Duration::from_secs(300));

    // Act from the host, through the port published on loopback
    rt.block_on(async {
        let mut c = learner_client(port).await.expect("learner reachable");
        let obs: Vec<f32> = (0..2 * HOPPER_OBS)
            .map(|i| (i as f32 * 0.37).sin())
            .collect();
        let r = c
            .act(ActRequest {
                obs: obs.clone(),
                batch_size: 2,
                deterministic: true,
                version: None,
                seed: None,
            })
            .await
            .expect("Act answers")
            .into_inner();
        assert_eq!(r.act_dim as usize, HOPPER_ACT);
        assert_eq!(r.actions.len(), 2 * HOPPER_ACT);
        assert!(r.actions.iter().all(|a| a.is_finite()), "{:?}", r.actions);
        assert!(r.version >= 3, "acted with version {}", r.version);
        let bad = c
            .act(ActRequest {
                obs: obs[..HOPPER_OBS + 1].to_vec(),
                batch_size: 2,
                deterministic: true,
                version: None,
                seed: None,
            })
            .await
            .expect_err("a wrong observation size is refused");
        assert_eq!(bad.code(), tonic::Code::InvalidArgument, "{bad:?}");
    });

    // the learner's Prometheus metrics, through the port published on loopback: the two Act
    // calls above are counted, and training is
    let metrics = format!("127.0.0.1:{}", cluster.learner_port(9100));
    let samples = scrape(&metrics);
    let act = |outcome: &str| {
        sample(
            &samples,
            &format!("mscv_policy_act_requests_total{{outcome=\"{outcome}\"}}"),
        )
    };
    assert!(act("ok").is_some_and(|n| n >= 1.0), "{samples:?}");
    assert!(act("error").is_some_and(|n| n >= 1.0), "{samples:?}");
    assert!(
        sample(&samples, "mscv_policy_act_seconds_count").is_some_and(|n| n >= 2.0),
        "{samples:?}"
    );
    assert!(
        sample(&samples, "mscv_learner_iteration").is_some_and(|n| n >= 3.0),
        "{samples:?}"
    );

    // the serve-only replica follows the learner and answers its health check inside the
    // network once it holds a policy
    wait_until(
        "the policy-server replica to serve",
        Duration::from_secs(60),
        || {
            run(cluster.compose().args([
                "exec",
                "-T",
                "policy-server",
                "grpc-health",
                "127.0.0.1:50061",
            ]))
            .status
            .success()
        },
    );

    // one actor dies; the other keeps the batches coming
    let victim = &actors[0];
    let killed = run(Command::new("docker").args(["kill", victim]));
    assert!(killed.status.success(), "docker kill: {}", text(&killed));
    let at_kill = learner_iteration(&rt, port).expect("learner answers");
    wait_for_iteration(&rt, port, at_kill + 2, Duration::from_secs(180));
    assert!(
        container_running(&actors[1]),
        "the other actor stopped:\n{}",
        container_logs(&actors[1])
    );

    // started again, it follows the newest policy and acts
    let started = run(Command::new("docker").args(["start", victim]));
    assert!(started.status.success(), "docker start: {}", text(&started));
    let after_start = learner_iteration(&rt, port).expect("learner answers");
    wait_until(
        "the restarted actor to act again",
        Duration::from_secs(120),
        || {
            container_logs(victim)
                .matches("first policy received")
                .count()
                >= 2
        },
    );
    wait_for_iteration(&rt, port, after_start + 2, Duration::from_secs(180));
    assert!(container_running(victim), "{}", container_logs(victim));
    let logs = container_logs(victim);
    let rejoined = logs
        .rsplit("first policy received")
        .next()
        .unwrap_or_default();
    assert!(
        rejoined.contains("acting") && !rejoined.contains("replay not receiving segments"),
        "the restarted actor does not deliver:\n{logs}"
    );

    // down, with nothing left behind
    let project = cluster.project.clone();
    drop(cluster);
    let label = format!("label=com.docker.compose.project={project}");
    let left = run(Command::new("docker").args(["ps", "-aq", "--filter", &label]));
    assert!(
        String::from_utf8_lossy(&left.stdout).trim().is_empty(),
        "containers left after down: {}",
        text(&left)
    );
    let volumes = run(Command::new("docker").args(["volume", "ls", "-q", "--filter", &label]));
    assert!(
        String::from_utf8_lossy(&volumes.stdout).trim().is_empty(),
        "volumes left after down: {}",
        text(&volumes)
    );
}
