//! `learner --actors N` with every real binary: the whole pipeline, a killed actor, a killed
//! model trainer and replay, a killed and resumed learner. Each run is tiny (Hopper, batches of 1000 steps) and takes well under
//! two minutes on two cores.

use std::time::Duration;

use mscv_tests::*;

const RUN_TIMEOUT: Duration = Duration::from_secs(240);

#[test]
fn the_whole_pipeline_trains_and_stops_its_children() {
    let _one = one_cluster_at_a_time();
    let run = run_dir("pipeline");
    let dir = run.path();
    let token = "pipeline-s3cret";
    let mut learner = start_learner(
        dir,
        &tiny_config("mscv", 3, 0),
        &["--actors", "2", "--token", token],
    );
    let pid = learner.id();
    wait_until("four children", Duration::from_secs(60), || {
        children_of(pid).len() == 4
    });
    let children = children_of(pid);
    let status = wait_exit(&mut learner, dir, RUN_TIMEOUT);
    assert!(
        status.success(),
        "{status}: {}",
        tail(&dir.join("learner.stderr"))
    );
    let s = summary(dir);
    assert_eq!(s["iterations"], 3, "{s}");
    assert_eq!(metric_steps(dir), vec![1, 2, 3]);
    assert_eq!(latest_checkpoint(dir), Some(3));
    for name in ["replay", "model-trainer", "actor-0", "actor-1"] {
        assert!(dir.join(format!("logs/{name}.log")).exists(), "{name}");
        assert!(dir.join(format!("cluster/{name}.toml")).exists(), "{name}");
    }
    for (child, name) in children {
        assert!(!alive(child), "{name} ({child}) outlived the learner");
    }
    // the user's token never lands in a file: the children hold credentials of their own,
    // made in cluster/secrets/ (replay and the model trainer only the learner's digest)
    let secrets = dir.join("cluster/secrets");
    for name in [
        "learner.sha256",
        "trainer.token",
        "actor-0.token",
        "actors.tokens",
    ] {
        assert!(secrets.join(name).exists(), "{name}");
    }
    assert!(
        !secrets.join("learner.token").exists(),
        "the user gave the learner's token"
    );
    for file in files_under(dir) {
        let bytes = std::fs::read(&file).unwrap();
        let found = bytes.windows(token.len()).any(|w| w == token.as_bytes());
        assert!(!found, "the token is in {}", file.display());
    }
}

#[test]
fn a_killed_actor_is_restarted_and_training_goes_on() {
    let _one = one_cluster_at_a_time();
    let run = run_dir("actor-kill");
    let dir = run.path();
    // more iterations than the test waits for: with a fixed few, the other actor could finish
    // the run inside the restart backoff, and no restart would ever be seen
    let mut learner = start_learner(dir, &tiny_config("trpo", 1000, 0), &["--actors", "2"]);
    let pid = learner.id();
    wait_until("the first iteration", Duration::from_secs(90), || {
        !metric_steps(dir).is_empty()
    });
    let (actor, _) = children_of(pid)
        .into_iter()
        .find(|(_, comm)| comm == "actor")
        .expect("an actor child");
    kill9(actor);
    let actor_logs = || -> String {
        ["actor-0", "actor-1"]
            .iter()
            .map(|n| std::fs::read_to_string(dir.join(format!("logs/{n}.log"))).unwrap_or_default())
            .collect()
    };
    wait_until("the actor's restart", Duration::from_secs(60), || {
        actor_logs().contains(" start 1 ---")
    });
    let at_restart = metric_steps(dir).len();
    wait_until(
        "two iterations after the restart",
        Duration::from_secs(120),
        || metric_steps(dir).len() >= at_restart + 2,
    );
    assert_eq!(
        children_of(pid)
            .iter()
            .filter(|(_, c)| c == "actor")
            .count(),
        2,
        "both actors run again"
    );
    terminate(pid);
    let status = wait_exit(&mut learner, dir, RUN_TIMEOUT);
    assert!(
        status.success(),
        "{status}: {}",
        tail(&dir.join("learner.stderr"))
    );
    let done = summary(dir)["iterations"].as_u64().unwrap() as usize;
    assert!(done >= at_restart + 2, "{done} iterations");
    let stderr = std::fs::read_to_string(dir.join("learner.stderr")).unwrap();
    assert!(
        stderr.contains("child exited") && stderr.contains("signal 9"),
        "{stderr}"
    );
}

/// The child of `pid` named `comm`, waiting for it to be there.
fn child_named(pid: u32, comm: &str) -> u32 {
    let mut found = None;
    wait_until(comm, Duration::from_secs(60), || {
        found = children_of(pid)
            .into_iter()
            .find(|(_, c)| c == comm)
            .map(|(p, _)| p);
        found.is_some()
    });
    found.unwrap()
}

#[test]
fn a_killed_model_trainer_resumes_without_pretraining_and_a_killed_replay_keeps_its_port() {
    let _one = one_cluster_at_a_time();
    let run = run_dir("service-kill");
    let dir = run.path();
    let mut learner = start_learner(dir, &tiny_config("mscv", 6, 0), &["--actors", "1"]);
    let pid = learner.id();
    wait_until("the first iteration", Duration::from_secs(120), || {
        !metric_steps(dir).is_empty()
    });
    kill9(child_named(pid, "model-trainer"));
    let log = dir.join("logs/model-trainer.log");
    let second_start = || {
        let text = std::fs::read_to_string(&log).unwrap_or_default();
        text.split_once(" start 1 ---")
            .map(|(_, after)| after.to_string())
    };
    wait_until(
        "the model trainer's restart",
        Duration::from_secs(60),
        || second_start().is_some_and(|t| t.contains("resumed from checkpoint")),
    );
    let at_replay_kill = metric_steps(dir).len();
    kill9(child_named(pid, "replay"));
    let status = wait_exit(&mut learner, dir, RUN_TIMEOUT);
    assert!(
        status.success(),
        "{status}: {}",
        tail(&dir.join("learner.stderr"))
    );
    assert!(at_replay_kill < 6, "the run ended before replay was killed");
    assert_eq!(metric_steps(dir), vec![1, 2, 3, 4, 5, 6]);
    let text = std::fs::read_to_string(&log).unwrap();
    let (first, restarted) = text.split_once(" start 1 ---").unwrap();
    assert!(first.contains("trainer: pretraining "), "{first}");
    assert!(
        !restarted.contains("trainer: pretraining "),
        "the restarted model trainer pretrained again:\n{restarted}"
    );
    // the supervisor's socket, inherited by each start: both serve on the same address
    let replay_log = std::fs::read_to_string(dir.join("logs/replay.log")).unwrap();
    let addrs: Vec<&str> = replay_log
        .lines()
        .filter(|l| l.contains("replay starting"))
        .filter_map(|l| l.split("addr=").nth(1))
        .map(|a| a.split_whitespace().next().unwrap_or(a))
        .collect();
    assert_eq!(addrs.len(), 2, "replay was not restarted:\n{replay_log}");
    assert_eq!(addrs[0], addrs[1], "{replay_log}");
}

#[test]
fn a_killed_learner_takes_its_children_down_and_resumes_from_its_checkpoint() {
    let _one = one_cluster_at_a_time();
    let run = run_dir("learner-kill");
    let dir = run.path();
    let config = tiny_config("mscv", 5, 0);
    let mut learner = start_learner(dir, &config, &["--actors", "1"]);
    let pid = learner.id();
    wait_until("checkpoint 2", Duration::from_secs(150), || {
        latest_checkpoint(dir).is_some_and(|i| i >= 2)
    });
    let children = children_of(pid);
    assert_eq!(children.len(), 3, "{children:?}");
    kill9(pid);
    let _ = learner.wait();
    let saved = latest_checkpoint(dir).unwrap();
    // the kernel's parent-death signal stops the children
    wait_until("the children to exit", Duration::from_secs(30), || {
        children.iter().all(|(c, _)| !alive(*c))
    });

    let mut resumed = start_learner(dir, &config, &["--actors", "1", "--resume"]);
    let status = wait_exit(&mut resumed, dir, RUN_TIMEOUT);
    assert!(
        status.success(),
        "{status}: {}",
        tail(&dir.join("learner.stderr"))
    );
    let stderr = std::fs::read_to_string(dir.join("learner.stderr")).unwrap();
    assert!(stderr.contains("resumed from checkpoint"), "{stderr}");
    assert!(saved < 5, "the first run finished before it was killed");
    assert_eq!(summary(dir)["iterations"], 5);
    // one row per iteration, none repeated across the kill
    assert_eq!(metric_steps(dir), vec![1, 2, 3, 4, 5]);
    assert_eq!(latest_checkpoint(dir), Some(5));
}

#[test]
fn every_process_serves_prometheus_metrics_that_move() {
    let _one = one_cluster_at_a_time();
    let run = run_dir("metrics");
    let dir = run.path();
    // far more iterations than it waits for: the learner is stopped once every number moved
    let mut learner = start_learner(
        dir,
        &tiny_config("mscv", 10_000, 0),
        &["--actors", "1", "--metrics-listen", "127.0.0.1:0"],
    );
    let addr = |log: &str| {
        let path = dir.join(log);
        let mut found = None;
        wait_until(
            &format!("the metrics address in {log}"),
            Duration::from_secs(90),
            || {
                found = metrics_addr(&path);
                found.is_some()
            },
        );
        found.unwrap()
    };
    let watched = [
        (addr("learner.stderr"), "mscv_learner_iteration"),
        (addr("learner.stderr"), "mscv_learner_env_steps_total"),
        (
            addr("logs/replay.log"),
            "mscv_replay_segments_accepted_total",
        ),
        (addr("logs/replay.log"), "mscv_replay_stored_steps"),
        (
            addr("logs/model-trainer.log"),
            "mscv_model_trainer_model_updates_total",
        ),
        (
            addr("logs/model-trainer.log"),
            "mscv_model_trainer_value_updates_total",
        ),
        (addr("logs/actor-0.log"), "mscv_actor_env_steps_total"),
    ];
    let value = |(addr, name): &(String, &str)| sample(&scrape(addr), name);
    let mut first = Vec::new();
    for w in &watched {
        let mut v = None;
        wait_until(
            &format!("{} above 0", w.1),
            Duration::from_secs(180),
            || {
                v = value(w).filter(|&x| x > 0.0);
                v.is_some()
            },
        );
        first.push(v.unwrap());
    }
    for (w, before) in watched.iter().zip(&first) {
        wait_until(
            &format!("{} to move on from {before}", w.1),
            Duration::from_secs(120),
            || value(w).is_some_and(|x| x > *before),
        );
    }
    let learner_m = &watched[0].0;
    let all = scrape(learner_m);
    for name in [
        "mscv_learner_charts_episode_return",
        "mscv_learner_losses_policy_kl",
        "mscv_learner_time_update_seconds",
        "mscv_learner_mscv_var_ratio",
    ] {
        assert!(sample(&all, name).is_some(), "{name} missing: {all:?}");
    }
    let replay = scrape(&watched[2].0);
    assert_eq!(
        sample(
            &replay,
            "mscv_replay_segments_rejected_total{reason=\"duplicate\"}"
        ),
        Some(0.0),
        "{replay:?}"
    );
    terminate(learner.id());
    let status = wait_exit(&mut learner, dir, RUN_TIMEOUT);
    assert!(
        status.success(),
        "{status}: {}",
        tail(&dir.join("learner.stderr"))
    );
}

/// Every child of `learner --actors` inherits the same environment, so TLS set up on one end
/// only (servers with a certificate, clients without the CA, or the reverse) can never work:
/// it is refused before anything starts, naming the variable that is missing, instead of the
/// first call failing with an HTTP/2 frame error.
#[test]
fn a_cluster_with_tls_on_one_end_only_is_refused_naming_what_is_missing() {
    let cases: [(&[(&str, &str)], &str); 2] = [
        (
            &[
                ("MSCV_TLS_CERT", "/nonexistent/server.pem"),
                ("MSCV_TLS_KEY", "/nonexistent/server.key"),
            ],
            "set MSCV_TLS_CA",
        ),
        (&[("MSCV_TLS_CA", "/nonexistent/ca.pem")], "MSCV_TLS_CERT"),
    ];
    for (i, (vars, missing)) in cases.into_iter().enumerate() {
        let run = run_dir(&format!("tls-half-{i}"));
        let dir = run.path();
        let stderr = std::fs::File::create(dir.join("learner.stderr")).unwrap();
        let mut cmd = std::process::Command::new(binary("learner"));
        cmd.args(["--actors", "1", "--algo", "trpo", "--no-progress"])
            .arg("--run-dir")
            .arg(dir)
            .env("NO_COLOR", "1")
            .env_remove("MSCV_TLS_CERT")
            .env_remove("MSCV_TLS_KEY")
            .env_remove("MSCV_TLS_CA")
            .stdin(std::process::Stdio::null())
            .stdout(std::process::Stdio::null())
            .stderr(stderr);
        for (k, v) in vars {
            cmd.env(k, v);
        }
        let mut learner = cmd.spawn().expect("learner starts");
        let status = wait_exit(&mut learner, dir, Duration::from_secs(60));
        let said = std::fs::read_to_string(dir.join("learner.stderr")).unwrap();
        assert!(!status.success(), "{vars:?}: started anyway: {said}");
        assert!(said.contains(missing), "{vars:?}: {said}");
        assert!(
            !said.contains("started child"),
            "{vars:?}: children started before the refusal: {said}"
        );
    }
}

/// `<dir>/metrics.csv` as its header and rows, by column name.
fn metrics_table(dir: &std::path::Path) -> (Vec<String>, Vec<Vec<f64>>) {
    let text = std::fs::read_to_string(dir.join("metrics.csv")).unwrap();
    let mut lines = text.lines();
    let header: Vec<String> = lines
        .next()
        .unwrap()
        .split(',')
        .map(str::to_string)
        .collect();
    let rows = lines
        .map(|l| {
            l.split(',')
                .map(|x| x.parse::<f64>().unwrap_or(f64::NAN))
                .collect()
        })
        .collect();
    (header, rows)
}

#[test]
fn both_wirings_fill_every_shared_column_with_the_same_meaning() {
    let _one = one_cluster_at_a_time();
    let iterations = 3;
    let mut tables = Vec::new();
    for (name, args) in [
        ("wiring-in-process", &["--in-process"][..]),
        ("wiring-distributed", &["--actors", "1"][..]),
    ] {
        let run = run_dir(name);
        let dir = run.path();
        let mut learner = start_learner(dir, &tiny_config("mscv", iterations, 0), args);
        let status = wait_exit(&mut learner, dir, RUN_TIMEOUT);
        assert!(
            status.success(),
            "{name}: {status}: {}",
            tail(&dir.join("learner.stderr"))
        );
        tables.push((name, metrics_table(dir)));
    }
    let (_, (in_process_header, _)) = &tables[0];
    // tiny_config: batches of 1000 steps; the gate is model_updates_per_1k_steps = 20 per 1000
    let (batch, gate) = (1000.0, 20.0);
    for (name, (header, rows)) in &tables {
        assert_eq!(header, in_process_header, "{name}: the columns differ");
        assert_eq!(rows.len(), iterations, "{name}");
        let col = |c: &str| header.iter().position(|h| h == c).unwrap();
        for (i, row) in rows.iter().enumerate() {
            let at = |c: &str| row[col(c)];
            // the x-axis: the steps of the learner's batches, nothing else
            assert_eq!(
                at("charts/env_steps"),
                batch * (i + 1) as f64,
                "{name} row {i}"
            );
            // the gate: every update used a model trained at least the configured count on
            // data sampled after its batch was in replay
            let age = at("model/updates_since_batch");
            assert!(age >= gate, "{name} row {i}: model age {age} < {gate}");
            // the model trainer's means over those updates, in both
            let loss = at("losses/model");
            assert!(
                loss.is_finite() && loss > 0.0,
                "{name} row {i}: model loss {loss}"
            );
            let value = at("losses/value");
            assert!(
                value.is_finite() && value >= 0.0,
                "{name} row {i}: value loss {value}"
            );
            let ess = at("losses/value_ess");
            assert!(
                ess > 0.0 && ess <= 1.0 + 1e-9,
                "{name} row {i}: value ESS fraction {ess}"
            );
            for c in ["time/collect_s", "time/model_value_s", "time/update_s"] {
                assert!(at(c) >= 0.0, "{name} row {i}: {c} = {}", at(c));
            }
        }
    }
}

#[test]
fn a_segment_of_absurd_rewards_inserted_into_a_training_cluster_is_refused_and_nothing_collapses() {
    let _one = one_cluster_at_a_time();
    let run = run_dir("poisoned");
    let dir = run.path();
    let token = "poison-s3cret";
    let (learner_port, replay_port) = (unused_port(), unused_port());
    let config = tiny_config("mscv", 6, learner_port)
        .replace("replay_port = 0", &format!("replay_port = {replay_port}"));
    let mut learner = start_learner(dir, &config, &["--actors", "2", "--token", token]);
    let rt = runtime();
    wait_until("the first iteration", Duration::from_secs(120), || {
        !metric_steps(dir).is_empty()
    });
    let version = learner_iteration(&rt, learner_port).expect("the learner answers Status");
    let response = rt.block_on(async {
        let ch = mscv_proto::connect(&format!("127.0.0.1:{replay_port}"))
            .await
            .unwrap();
        // a remote actor's credential (actor ids from 2 on): the learner's token may not insert
        let remote = std::fs::read_to_string(dir.join("cluster/secrets/remote-actors.token"))
            .expect("the remote actors' token");
        let mut c = mscv_proto::client::replay_client(
            ch,
            mscv_proto::BearerToken::new(Some(remote.trim())).unwrap(),
        );
        // an 8-step Hopper segment of the current policy whose rewards are 1e30: what one broken
        // or hostile actor sends
        let segment =
            mscv_proto::v1::Segment::from(&mscv_harness::poison::absurd_segment(version, 11, 3));
        let r = c
            .insert(tokio_stream::iter(vec![segment]))
            .await
            .unwrap()
            .into_inner();
        let stats = c
            .stats(mscv_proto::v1::ReplayStatsRequest {})
            .await
            .unwrap()
            .into_inner();
        (r, stats)
    });
    let (inserted, stats) = response;
    assert_eq!(inserted.accepted, 0, "{inserted:?}");
    assert_eq!(
        stats.rejected_by_reason.get("out_of_bounds"),
        Some(&1),
        "{stats:?}"
    );
    let status = wait_exit(&mut learner, dir, RUN_TIMEOUT);
    assert!(
        status.success(),
        "{status}: {}",
        tail(&dir.join("learner.stderr"))
    );
    let (header, rows) = metrics_table(dir);
    let col = |c: &str| header.iter().position(|h| h == c).unwrap();
    for row in &rows {
        assert_eq!(row[col("health/collapsed")], 0.0, "{row:?}");
        assert!(row[col("health/trainer_value_ev")] > -10.0, "{row:?}");
    }
    assert_eq!(rows.len(), 6);
}

#[test]
fn a_model_trainer_whose_value_function_collapses_is_rolled_back_and_the_run_goes_on() {
    let _one = one_cluster_at_a_time();
    let run = run_dir("collapse");
    let dir = run.path();
    let token = "collapse-s3cret";
    let (learner_port, model_port) = (unused_port(), unused_port());
    let iterations = 10;
    let config = tiny_config("mscv", iterations, learner_port)
        .replace("model_port = 0", &format!("model_port = {model_port}"));
    let mut learner = start_learner(dir, &config, &["--actors", "2", "--token", token]);
    let rt = runtime();
    wait_until("two healthy iterations", Duration::from_secs(120), || {
        metric_steps(dir).len() >= 2
    });
    // the model trainer's own value function made to explain nothing: every number finite and
    // its values within what the data allows, so it passes every check at the door; from here
    // on every snapshot the trainer publishes carries it, until the learner rolls it back
    rt.block_on(async {
        let ch = mscv_proto::connect(&format!("127.0.0.1:{model_port}"))
            .await
            .unwrap();
        let mut c = mscv_proto::client::model_client(
            ch,
            mscv_proto::BearerToken::new(Some(token)).unwrap(),
        );
        let mut s = c
            .get_model(mscv_proto::v1::GetModelRequest { version: None })
            .await
            .unwrap()
            .into_inner();
        s.value = mscv_harness::poison::value_explaining_nothing(&s.value, 1e4)
            .unwrap()
            .into();
        c.roll_back(mscv_proto::v1::RollBackRequest {
            snapshot: Some(s),
            reason: "a test: a value function that explains nothing".into(),
        })
        .await
        .unwrap();
    });
    let status = wait_exit(&mut learner, dir, RUN_TIMEOUT);
    let stderr = tail(&dir.join("learner.stderr"));
    assert!(status.success(), "{status}: {stderr}");
    let (header, rows) = metrics_table(dir);
    assert_eq!(rows.len(), iterations, "the run went on to the end");
    let col = header.iter().position(|h| h == "health/collapsed").unwrap();
    let flags: Vec<f64> = rows.iter().map(|r| r[col]).collect();
    let ev = header
        .iter()
        .position(|h| h == "health/trainer_value_ev")
        .unwrap();
    let evs: Vec<f64> = rows.iter().map(|r| r[ev]).collect();
    let first = flags.iter().position(|&f| f == 1.0);
    let Some(first) = first else {
        panic!("the collapse is flagged: {flags:?}, trainer EV {evs:?}");
    };
    // recovered: a healthy iteration after it (a value function that half collapsed, not past
    // the bound, can itself become what a later rollback returns to, so more collapses may
    // follow in a run this small; docs/FAULTS.md)
    assert!(
        flags[first + 1..].contains(&0.0),
        "healthy again: {flags:?}, trainer EV {evs:?}; {stderr}"
    );
    let learner_log = std::fs::read_to_string(dir.join("learner.stderr")).unwrap();
    assert!(
        learner_log.contains("the model trainer was rolled back to the networks of model version"),
        "{stderr}"
    );
    let trainer_log = std::fs::read_to_string(dir.join("logs/model-trainer.log")).unwrap();
    assert!(
        trainer_log
            .matches("networks rolled back by request")
            .count()
            >= 2,
        "the test's rollback and the learner's"
    );
}
