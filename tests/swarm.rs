//! `docker stack deploy` on a real single-node swarm, of `deploy/swarm/stack.yml` (training
//! runs with TLS between the services, made by `deploy/swarm/tls-secrets.sh`, the remote actors scale 1 -> 3 and each contributes segments (replay's per-actor
//! counters), a killed remote-actor task is replaced and training goes on) and of
//! `deploy/swarm/grid.yml` (a small table1 grid as a replicated job, one task per run, every
//! run directory on one volume, the table assembled from them); removing a stack leaves no
//! service, container, network, secret or volume of it. A swarm is initialized only if none is
//! active, and left again afterwards; the tests take turns (one swarm at a time in this
//! process). Needs a Docker engine: where none answers `docker info` the tests say so and pass,
//! unless `MSCV_REQUIRE_DOCKER` is set (CI sets it); `MSCV_SKIP_DOCKER=1` skips them on purpose.
//! `cargo test swarm` runs just these, and the multi-node swarm of `tests/swarm_nodes.rs`.

use std::path::PathBuf;
use std::process::Command;
use std::time::{Duration, Instant};

use mscv_tests::stack::*;
use mscv_tests::*;

/// Everything the test made, undone in reverse when dropped (also after a failure).
struct Swarm {
    stack: String,
    image: String,
    secrets: Secrets,
    /// iceoryx2's folder for the containers; removed when this drops, after the stack is gone
    iox: tempfile::TempDir,
    /// The node folder bound as the containers' /dev/shm: one of the test's own, so that the
    /// segments of actors that `docker stack rm` kills go with it instead of staying in the
    /// host's /dev/shm.
    shm: PathBuf,
    membership: Membership,
}

impl Drop for Swarm {
    fn drop(&mut self) {
        if std::thread::panicking() {
            dump_service_logs(
                &self.stack,
                &[
                    "learner",
                    "replay",
                    "remote-actor",
                    "actor",
                    "model-trainer",
                ],
                30,
            );
        }
        remove_stack(&self.stack, &["state"], Duration::from_secs(60));
        // the secrets are removed with their guard, after this
        let _ = run(&mut docker(&[
            "node",
            "update",
            "--label-rm",
            "mscv.role",
            &self.membership.node,
        ]));
        let _ = run(&mut docker(&["image", "rm", "--force", &self.image]));
        // `iox` is removed with its guard, dropped after this
        let _ = std::fs::remove_dir_all(&self.shm);
        // the membership is dropped after this: the swarm is left last
    }
}

#[test]
fn swarm_stack_scales_remote_actors_replaces_a_killed_one_and_leaves_nothing() {
    if !docker_engine_or_skip() {
        return;
    }
    let id = std::process::id();
    let membership = join_swarm();
    let iox = container_dir(&format!("mscv-swarm-iox-{id}-"));
    let swarm = Swarm {
        stack: format!("mscvswarm{id}"),
        image: format!("mscv-swarm-test:{id}"),
        secrets: Secrets::create(
            &format!("mscv_token_{id}"),
            &format!("swarm-test-{id}"),
            &format!("mscv_tls_{id}"),
        ),
        iox,
        // on the host's tmpfs, as /dev/shm itself is
        shm: PathBuf::from(format!("/dev/shm/mscv-swarm-{id}")),
        membership,
    };
    for dir in [swarm.iox.path(), swarm.shm.as_path()] {
        std::fs::create_dir_all(dir).unwrap();
        // the containers' user must own iceoryx2's folders
        chown_to_containers(dir);
    }

    ok(&mut docker(&[
        "node",
        "update",
        "--label-add",
        "mscv.role=main",
        &swarm.membership.node,
    ]));
    build_image(&swarm.image);

    let host_shm_before = iceoryx2_files("/dev/shm");
    let (learner_port, replay_port) = (unused_port(), unused_port());
    ok(
        docker(&["stack", "deploy", "-c", "stack.yml", &swarm.stack])
            .current_dir(repo_root().join("deploy/swarm"))
            .env("MSCV_IMAGE", &swarm.image)
            .env("MSCV_SECRET", format!("mscv_token_{id}"))
            .env("MSCV_TLS_SECRETS", format!("mscv_tls_{id}"))
            .env("MSCV_ALGO", "trpo")
            .env("MSCV_PORT", learner_port.to_string())
            .env("MSCV_REPLAY_PORT", replay_port.to_string())
            .env("MSCV_IOX_DIR", swarm.iox.path())
            .env("MSCV_SHM_DIR", &swarm.shm),
    );

    // the stack serves TLS: the test dials the published ports as a client outside would
    let learner = Dial::tls(learner_port, swarm.secrets.ca_pem(), "localhost");
    let replay = Dial::tls(replay_port, swarm.secrets.ca_pem(), "localhost");
    let rt = runtime();
    wait_until("three iterations", Duration::from_secs(300), || {
        learner_iteration(&rt, &learner).is_some_and(|i| i >= 3)
    });
    wait_until(
        "the first remote actor's segments",
        Duration::from_secs(120),
        || {
            let a = replay_actor_counts(&rt, &replay);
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
            let a = replay_actor_counts(&rt, &replay);
            [1001, 1002, 1003].iter().all(|&i| segments_of(&a, i) > 0)
        },
    );
    let remote: Vec<String> = replay_actor_counts(&rt, &replay)
        .into_iter()
        .filter(|a| a.id >= 1000)
        .map(|a| a.transport)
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
    let before = segments_of(&replay_actor_counts(&rt, &replay), 1002);
    let at_kill = learner_iteration(&rt, &learner).unwrap_or(0);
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
        || segments_of(&replay_actor_counts(&rt, &replay), 1002) > before,
    );
    wait_until("training to go on", Duration::from_secs(120), || {
        learner_iteration(&rt, &learner).is_some_and(|i| i >= at_kill + 2)
    });

    assert!(
        !iceoryx2_files(swarm.shm.to_str().unwrap()).is_empty(),
        "replay and its actors did not use the stack's /dev/shm folder"
    );
    let left = remove_stack(&swarm.stack, &["state"], Duration::from_secs(90));
    assert!(left.is_empty(), "left behind: {left:?}");
    // the actors were killed, not stopped: their segments stayed in the folder, not the host's
    let new: Vec<String> = iceoryx2_files("/dev/shm")
        .into_iter()
        .filter(|f| !host_shm_before.contains(f))
        .collect();
    assert!(new.is_empty(), "left in the host's /dev/shm: {new:?}");
}

/// The iceoryx2 files directly in `dir`.
fn iceoryx2_files(dir: &str) -> Vec<String> {
    std::fs::read_dir(dir)
        .map(|d| {
            d.filter_map(|e| e.ok())
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| n.starts_with("iox2_"))
                .collect()
        })
        .unwrap_or_default()
}

/// What the grid test made, undone when dropped (also after a failure).
struct Grid {
    stack: String,
    image: String,
    /// The shared volume's folder; removed when this drops, after the stack is gone
    out: tempfile::TempDir,
    // dropped last: the swarm is left after the stack is gone
    membership: Membership,
}

impl Drop for Grid {
    fn drop(&mut self) {
        if std::thread::panicking() {
            let out = run(&mut docker(&[
                "service",
                "ps",
                "--no-trunc",
                &format!("{}_run", self.stack),
            ]));
            eprintln!("---- tasks ----\n{}", text(&out));
            for log in files_under(self.out.path())
                .into_iter()
                .filter(|p| p.ends_with("learner.log"))
            {
                eprintln!("---- {} ----\n{}", log.display(), tail(&log));
            }
        }
        remove_stack(&self.stack, &["runs"], Duration::from_secs(60));
        let _ = run(&mut docker(&["image", "rm", "--force", &self.image]));
        // `out` is removed with its guard, dropped after this
    }
}

/// `(slot, current state)` of every task of `service`, retries included.
fn tasks(service: &str) -> Vec<(String, String)> {
    let out = run(&mut docker(&[
        "service",
        "ps",
        "--no-trunc",
        "--format",
        "{{.Name}}|{{.CurrentState}}",
        service,
    ]));
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter_map(|l| {
            let (name, state) = l.split_once('|')?;
            // `<service>.<slot>` (or `\_ <service>.<slot>` for an earlier attempt)
            let slot = name.rsplit('.').next()?.to_string();
            Some((slot, state.to_string()))
        })
        .collect()
}

#[test]
fn swarm_grid_runs_one_job_per_run_on_a_shared_volume_and_the_report_assembles_them() {
    if !docker_engine_or_skip() {
        return;
    }
    let id = std::process::id();
    let membership = join_swarm();
    // after the other swarm test's turn
    let started = Instant::now();
    let grid = Grid {
        stack: format!("mscvgrid{id}"),
        image: format!("mscv-grid-test:{id}"),
        out: container_dir(&format!("mscv-swarm-grid-{id}-")),
        membership,
    };
    // the shared volume: on one node a folder of the host (the local driver's bind), owned by
    // the containers' user; with the study's config file inside it
    chown_to_containers(grid.out.path());
    let config = "[collect]\nnum_envs = 1\n\n[algorithm.model]\nhidden = [32, 32]\n\
                  pretrain_steps = 50\nminibatch = 64\n\n[algorithm.value]\nminibatch = 64\n";
    std::fs::write(grid.out.path().join("tiny.toml"), config).unwrap();
    build_image(&grid.image);
    let deployed = Instant::now();

    // Swimmer, MSCV and TRPO, two seeds: four runs of two 1000-step iterations
    let grid_args = "--tasks=Swimmer-v5 --algos=mscv,trpo --seeds=0,1 --budget=2 \
                     --batch-steps=1000 --eval-every=0";
    let listed = ok(Command::new(binary("table1"))
        .args(grid_args.split_whitespace())
        .arg("--list"));
    let n = listed.lines().count();
    assert_eq!(n, 4, "{listed}");
    ok(docker(&["stack", "deploy", "-c", "grid.yml", &grid.stack])
        .current_dir(repo_root().join("deploy/swarm"))
        .env("MSCV_IMAGE", &grid.image)
        .env(
            "MSCV_GRID_ARGS",
            format!("{grid_args} --config=/var/lib/mscv/tiny.toml"),
        )
        .env("MSCV_GRID_RUNS", n.to_string())
        .env("MSCV_GRID_PER_NODE", "2")
        .env("MSCV_GRID_VOLUME_TYPE", "none")
        .env("MSCV_GRID_VOLUME_OPTS", "bind")
        .env("MSCV_GRID_VOLUME_DEVICE", grid.out.path()));

    let service = format!("{}_run", grid.stack);
    wait_until(
        "every task of the grid's job to complete",
        Duration::from_secs(300),
        || {
            let t = tasks(&service);
            let failed: Vec<_> = t
                .iter()
                .filter(|(_, s)| s.starts_with("Failed") || s.starts_with("Rejected"))
                .collect();
            assert!(failed.is_empty(), "failed tasks: {t:?}");
            t.iter().filter(|(_, s)| s.starts_with("Complete")).count() == n
        },
    );
    let done = tasks(&service);
    assert_eq!(done.len(), n, "one task per run, none retried: {done:?}");
    // slots 1.. by number, slot 0 by the node's ID
    let mut slots: Vec<String> = done.into_iter().map(|(slot, _)| slot).collect();
    slots.sort();
    let node = grid.membership.node.clone();
    assert_eq!(slots, ["1", "2", "3", node.as_str()], "task slots");
    let ran = deployed.elapsed();

    // each run's directory, written through the volume by its own task
    let mut names = Vec::new();
    for line in listed.lines() {
        let name = line.split('\t').nth(4).unwrap().rsplit('/').next().unwrap();
        let dir = grid.out.path().join("runs").join(name);
        assert_eq!(metric_steps(&dir), [1, 2], "{}", dir.display());
        let s = summary(&dir);
        assert_eq!(s["iterations"], 2, "{}", dir.display());
        names.push(name.to_string());
    }
    let mut on_disk: Vec<String> = std::fs::read_dir(grid.out.path().join("runs"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    on_disk.sort();
    names.sort();
    assert_eq!(on_disk, names, "exactly the grid's runs");

    // the table, from the host, over the same folder
    let report = ok(Command::new(binary("table1"))
        .args(grid_args.split_whitespace())
        .arg(format!(
            "--config={}",
            grid.out.path().join("tiny.toml").display()
        ))
        .arg(format!("--out={}", grid.out.path().display()))
        .arg("--report-only"));
    for algo in ["mscv", "trpo"] {
        let row = format!("| Swimmer-v5 | 90 | {algo} | 0, 1 |");
        assert!(report.contains(&row), "no row {row:?} in\n{report}");
    }
    for name in &names {
        assert!(report.contains(&format!("| {name} | 2 |")), "{report}");
    }

    let left = remove_stack(&grid.stack, &["runs"], Duration::from_secs(90));
    assert!(left.is_empty(), "left behind: {left:?}");
    eprintln!(
        "swarm grid: {n} runs complete {:.0} s after the deploy; {:.0} s in all (swarm, image, \
         report and clean-up included)",
        ran.as_secs_f64(),
        started.elapsed().as_secs_f64()
    );
}
