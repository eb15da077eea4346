//! `docker stack deploy` of `deploy/swarm/stack.yml` on a real single-node swarm: training
//! runs, the remote actors scale 1 -> 3 and each contributes segments (replay's per-actor
//! counters), a killed remote-actor task is replaced and training goes on, and removing the
//! stack leaves no service, network, secret or volume. A swarm is initialized only if none is
//! active, and left again afterwards. Needs a Docker engine: ignored by a plain `cargo test`;
//! `scripts/test.sh` runs it when an engine answers (`cargo test swarm -- --ignored`).

use std::path::PathBuf;
use std::process::Command;
use std::time::{Duration, Instant};

use mscv_proto::client;
use mscv_proto::v1::ReplayStatsRequest;
use mscv_tests::*;

fn ok(cmd: &mut Command) -> String {
    let out = run(cmd);
    assert!(out.status.success(), "{cmd:?}: {}", text(&out));
    String::from_utf8_lossy(&out.stdout).trim().to_string()
}

fn docker(args: &[&str]) -> Command {
    let mut c = Command::new("docker");
    c.args(args);
    c
}

/// A port nothing listens on now (the engine binds it when it publishes; a race with another
/// process is possible but unlikely, and fails the deploy loudly).
fn unused_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// Everything the test made, undone in reverse when dropped (also after a failure).
struct Swarm {
    stack: String,
    image: String,
    secret: String,
    node: String,
    iox: PathBuf,
    we_initialized: bool,
}

impl Drop for Swarm {
    fn drop(&mut self) {
        if std::thread::panicking() {
            for svc in [
                "learner",
                "replay",
                "remote-actor",
                "actor",
                "model-trainer",
            ] {
                let out = run(&mut docker(&[
                    "service",
                    "logs",
                    "--tail",
                    "30",
                    &format!("{}_{svc}", self.stack),
                ]));
                eprintln!(
                    "---- {svc} ----\n{}{}",
                    String::from_utf8_lossy(&out.stdout),
                    String::from_utf8_lossy(&out.stderr)
                );
            }
        }
        let _ = run(&mut docker(&["stack", "rm", &self.stack]));
        // services go first; their networks and volumes can be removed once the tasks are gone
        let deadline = Instant::now() + Duration::from_secs(60);
        while Instant::now() < deadline && !left_behind(&self.stack).is_empty() {
            let _ = run(&mut docker(&[
                "volume",
                "rm",
                &format!("{}_state", self.stack),
            ]));
            std::thread::sleep(Duration::from_millis(500));
        }
        let _ = run(&mut docker(&["secret", "rm", &self.secret]));
        let _ = run(&mut docker(&[
            "node",
            "update",
            "--label-rm",
            "mscv.role",
            &self.node,
        ]));
        if self.we_initialized {
            let _ = run(&mut docker(&["swarm", "leave", "--force"]));
        }
        let _ = run(&mut docker(&["image", "rm", "--force", &self.image]));
        let _ = std::fs::remove_dir_all(&self.iox);
    }
}

/// The stack's services, networks and volumes that still exist.
fn left_behind(stack: &str) -> Vec<String> {
    let filter = format!("name={stack}_");
    let mut left = Vec::new();
    for what in ["service", "network", "volume"] {
        let out = run(&mut docker(&[what, "ls", "-q", "--filter", &filter]));
        left.extend(
            String::from_utf8_lossy(&out.stdout)
                .lines()
                .filter(|l| !l.trim().is_empty())
                .map(|l| format!("{what} {l}")),
        );
    }
    left
}

/// Segments replay accepted per actor id (and its transport).
fn actors(rt: &tokio::runtime::Runtime, port: u16) -> Vec<(u32, String, u64)> {
    rt.block_on(async {
        let Ok(ch) = mscv_proto::connect(&format!("127.0.0.1:{port}")).await else {
            return Vec::new();
        };
        let mut c = client::replay_client(ch, mscv_proto::BearerToken::default());
        match c.stats(ReplayStatsRequest {}).await {
            Ok(s) => s
                .into_inner()
                .actors
                .into_iter()
                .map(|a| (a.actor_id, a.transport, a.segments))
                .collect(),
            Err(_) => Vec::new(),
        }
    })
}

fn segments_of(actors: &[(u32, String, u64)], id: u32) -> u64 {
    actors.iter().find(|a| a.0 == id).map_or(0, |a| a.2)
}

#[test]
#[ignore = "needs a Docker engine; scripts/test.sh runs it"]
fn swarm_stack_scales_remote_actors_replaces_a_killed_one_and_leaves_nothing() {
    if !docker_engine_or_skip() {
        return;
    }
    let id = std::process::id();
    let state = ok(&mut docker(&[
        "info",
        "--format",
        "{{.Swarm.LocalNodeState}}",
    ]));
    let we_initialized = state != "active";
    if we_initialized {
        ok(&mut docker(&[
            "swarm",
            "init",
            "--advertise-addr",
            "127.0.0.1",
        ]));
    }
    let node = ok(&mut docker(&["info", "--format", "{{.Swarm.NodeID}}"]));
    let iox = std::env::temp_dir().join(format!("mscv-swarm-iox-{id}"));
    let swarm = Swarm {
        stack: format!("mscvswarm{id}"),
        image: format!("mscv-swarm-test:{id}"),
        secret: format!("mscv_token_{id}"),
        node,
        iox,
        we_initialized,
    };
    std::fs::create_dir_all(&swarm.iox).unwrap();
    // the containers' user must own iceoryx2's folder
    // SAFETY: chown(2) on a path of our own
    let c_path = std::ffi::CString::new(swarm.iox.to_str().unwrap()).unwrap();
    assert_eq!(
        unsafe { libc::chown(c_path.as_ptr(), 10001, 10001) },
        0,
        "chown"
    );

    ok(&mut docker(&[
        "node",
        "update",
        "--label-add",
        "mscv.role=main",
        &swarm.node,
    ]));
    let mut secret = docker(&["secret", "create", &swarm.secret, "-"]);
    secret.stdin(std::process::Stdio::piped());
    let mut child = secret.stdout(std::process::Stdio::null()).spawn().unwrap();
    {
        use std::io::Write;
        child
            .stdin
            .take()
            .unwrap()
            .write_all(format!("swarm-test-{id}").as_bytes())
            .unwrap();
    }
    assert!(child.wait().unwrap().success(), "secret create");
    build_image(&swarm.image);

    let (learner_port, replay_port) = (unused_port(), unused_port());
    ok(
        docker(&["stack", "deploy", "-c", "stack.yml", &swarm.stack])
            .current_dir(repo_root().join("deploy/swarm"))
            .env("MSCV_IMAGE", &swarm.image)
            .env("MSCV_SECRET", &swarm.secret)
            .env("MSCV_ALGO", "trpo")
            .env("MSCV_PORT", learner_port.to_string())
            .env("MSCV_REPLAY_PORT", replay_port.to_string())
            .env("MSCV_IOX_DIR", &swarm.iox),
    );

    let rt = runtime();
    wait_until("three iterations", Duration::from_secs(300), || {
        learner_iteration(&rt, learner_port).is_some_and(|i| i >= 3)
    });
    wait_until(
        "the first remote actor's segments",
        Duration::from_secs(120),
        || {
            let a = actors(&rt, replay_port);
            segments_of(&a, 1001) > 0 && segments_of(&a, 1) > 0
        },
    );

    ok(&mut docker(&[
        "service",
        "scale",
        "--detach",
        &format!("{}_remote-actor=3", swarm.stack),
    ]));
    wait_until(
        "three remote actors contributing",
        Duration::from_secs(180),
        || {
            let a = actors(&rt, replay_port);
            [1001, 1002, 1003].iter().all(|&i| segments_of(&a, i) > 0)
        },
    );
    let remote: Vec<String> = actors(&rt, replay_port)
        .into_iter()
        .filter(|a| a.0 >= 1000)
        .map(|a| a.1)
        .collect();
    assert!(remote.iter().all(|t| t == "grpc"), "{remote:?}");

    // one remote-actor task killed: the swarm starts another in its slot, and it contributes
    let victim = ok(&mut docker(&[
        "ps",
        "-q",
        "--filter",
        &format!("name={}_remote-actor.2.", swarm.stack),
    ]));
    assert!(!victim.is_empty(), "no container of slot 2");
    let before = segments_of(&actors(&rt, replay_port), 1002);
    let at_kill = learner_iteration(&rt, learner_port).unwrap_or(0);
    ok(&mut docker(&["kill", victim.lines().next().unwrap()]));
    wait_until("a new task in slot 2", Duration::from_secs(120), || {
        let now = ok(&mut docker(&[
            "ps",
            "-q",
            "--filter",
            &format!("name={}_remote-actor.2.", swarm.stack),
        ]));
        !now.is_empty() && !now.contains(victim.lines().next().unwrap())
    });
    wait_until(
        "the replacement to contribute",
        Duration::from_secs(120),
        || segments_of(&actors(&rt, replay_port), 1002) > before,
    );
    wait_until("training to go on", Duration::from_secs(120), || {
        learner_iteration(&rt, learner_port).is_some_and(|i| i >= at_kill + 2)
    });

    ok(&mut docker(&["stack", "rm", &swarm.stack]));
    let deadline = Instant::now() + Duration::from_secs(90);
    loop {
        let _ = run(&mut docker(&[
            "volume",
            "rm",
            &format!("{}_state", swarm.stack),
        ]));
        let left = left_behind(&swarm.stack);
        if left.is_empty() {
            break;
        }
        assert!(Instant::now() < deadline, "left behind: {left:?}");
        std::thread::sleep(Duration::from_millis(500));
    }
}
