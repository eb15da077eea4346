//! A real three-node Docker Swarm on one machine, running `deploy/swarm/stack.yml`: this host's
//! engine is the manager (labelled `mscv.role=main`: learner, replay, the model trainer and the
//! shared-memory actors), and two more engines, each in a network namespace of its own (own data
//! and exec roots, socket, cgroup parent and hostname) on a private bridge, join as workers and
//! run the remote actors, spread one per worker, reaching replay across the overlay network over
//! TLS. The images reach the workers by `docker save | docker load` (no registry). One swarm,
//! in phases:
//!
//! 1. every remote actor contributes (replay's per-actor counters), each from its own worker;
//! 2. rolling update: the remote actors move to a new image one task at a time while the learner
//!    keeps iterating (no iteration interval over twice the median);
//! 3. node loss: a worker dies (its link cut, every process of it SIGKILLed): the swarm marks it
//!    down, its actor runs again on the other worker and contributes, training never stops;
//! 4. partition: the other worker's link is down for 15 s: its actors stall, then contribute
//!    again; what they queued meanwhile is accepted or refused as stale, not stored twice;
//! 5. the learner's container killed: the swarm restarts it, and it resumes from the checkpoint
//!    on its volume with its history (metrics.csv, each iteration once) intact.
//!
//! Throughout, replay's counters show no accepted segment lost (no sequence gap) and none
//! counted twice. Everything is removed at the end, also after a failure (the stack, the
//! secrets and images, the workers' engines and their processes, their mounts and data roots,
//! namespaces, links, the bridge and its firewall rule, and the swarm), and leftovers of an
//! earlier run that was killed are removed first.
//!
//! Needs root, iproute2, nsenter/unshare, fuse-overlayfs and a Docker engine that is in no
//! swarm; elsewhere it says why and passes, unless `MSCV_REQUIRE_DOCKER` or `MSCV_REQUIRE_NETNS`
//! is set (CI sets both); `MSCV_SKIP_DOCKER=1` skips it.

use std::path::PathBuf;
use std::process::Stdio;
use std::time::{Duration, Instant};

use mscv_tests::nodes::*;
use mscv_tests::stack::*;
use mscv_tests::*;

/// The learner's iteration, polled every 100 ms on a thread of its own: `(when, iteration)`
/// at each change.
struct Clock {
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    thread: std::thread::JoinHandle<Vec<(Instant, u64)>>,
}

impl Clock {
    fn start(learner: Dial) -> Clock {
        use std::sync::atomic::Ordering;
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let stopped = stop.clone();
        let thread = std::thread::spawn(move || {
            let rt = runtime();
            let mut ticks: Vec<(Instant, u64)> = Vec::new();
            while !stopped.load(Ordering::Relaxed) {
                if let Some(i) = learner_iteration(&rt, &learner)
                    && ticks.last().is_none_or(|&(_, last)| i > last)
                {
                    ticks.push((Instant::now(), i));
                }
                std::thread::sleep(Duration::from_millis(100));
            }
            ticks
        });
        Clock { stop, thread }
    }

    fn stop(self) -> Vec<(Instant, u64)> {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        self.thread.join().expect("the clock's thread")
    }
}

/// The learner's `eval_every` in the stack's config (`deploy/config/learner.toml`).
fn eval_every() -> u64 {
    let config = std::fs::read_to_string(repo_root().join("deploy/config/learner.toml")).unwrap();
    config
        .lines()
        .find_map(|l| {
            l.strip_prefix("eval_every")?
                .trim()
                .strip_prefix('=')?
                .trim()
                .parse()
                .ok()
        })
        .unwrap_or(0)
}

fn median(xs: &[f64]) -> f64 {
    let mut v = xs.to_vec();
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Everything the test made on this engine, undone when dropped (also after a failure): the
/// stack first, then the secrets and images, the workers, and the swarm last.
struct Cluster {
    stack: String,
    images: Vec<String>,
    iox: tempfile::TempDir,
    shm: PathBuf,
    secrets: Secrets,
    nodes: Nodes,
    /// held for its drop: the swarm is left last
    _membership: Membership,
}

impl Drop for Cluster {
    fn drop(&mut self) {
        if std::thread::panicking() {
            let ps = run(&mut docker(&[
                "service",
                "ps",
                "--no-trunc",
                &format!("{}_remote-actor", self.stack),
            ]));
            eprintln!("---- remote-actor tasks ----\n{}", text(&ps));
            eprintln!(
                "---- nodes ----\n{}",
                text(&run(&mut docker(&["node", "ls"])))
            );
            dump_service_logs(
                &self.stack,
                &["learner", "replay", "remote-actor", "model-trainer"],
                25,
            );
        }
        let left = remove_stack(&self.stack, &["state"], Duration::from_secs(60));
        if !left.is_empty() {
            eprintln!("swarm nodes: still there after docker stack rm: {left:?}");
        }
        for image in &self.images {
            let _ = run(&mut docker(&["image", "rm", "--force", image]));
        }
        let _ = std::fs::remove_dir_all(&self.shm);
        // then the secrets, the workers (Nodes) and the swarm (Membership), in field order
    }
}

#[test]
fn swarm_of_three_nodes_survives_node_loss_partition_rolling_update_and_learner_restart() {
    let required = std::env::var_os("MSCV_REQUIRE_DOCKER").is_some()
        || std::env::var_os("MSCV_REQUIRE_NETNS").is_some();
    if !docker_engine_or_skip() {
        return;
    }
    if let Some(why) = missing_prerequisite() {
        assert!(!required, "MSCV_REQUIRE_DOCKER/NETNS is set, but {why}");
        eprintln!("swarm nodes: skipped: {why}");
        return;
    }
    let started = Instant::now();
    let pid = std::process::id();
    remove_stale_swarm();
    let nodes = match make_nodes() {
        Ok(n) => n,
        Err(why) => {
            assert!(
                !required,
                "MSCV_REQUIRE_DOCKER/NETNS is set, but engines in namespaces cannot run: {why}"
            );
            eprintln!("swarm nodes: skipped: {why}");
            return;
        }
    };
    let membership = match init_swarm(
        &nodes.manager_addr(),
        &["--dispatcher-heartbeat", FAST_HEARTBEAT],
    ) {
        Ok(m) => m,
        Err(why) => {
            // a swarm of the user's: other engines must not join it
            assert!(!required, "MSCV_REQUIRE_DOCKER is set, but {why}");
            eprintln!("swarm nodes: skipped: {why}");
            return;
        }
    };
    let manager = membership.node.clone();
    ok(&mut docker(&[
        "node",
        "update",
        "--label-add",
        "mscv.role=main",
        "--label-add",
        &format!("{TEST_LABEL}={pid}"),
        &manager,
    ]));
    let image = format!("{IMAGE_REPO}:{pid}");
    let rollout = format!("{IMAGE_REPO}:{pid}-rollout");
    let cluster = Cluster {
        stack: format!("mscvnodes{pid}"),
        images: vec![image.clone(), rollout.clone()],
        iox: container_dir(&format!("mscv-nodes-iox-{pid}-")),
        shm: PathBuf::from(format!("/dev/shm/mscv-nodes-{pid}")),
        secrets: Secrets::create(
            &format!("mscv_token_nodes_{pid}"),
            &format!("nodes-test-{pid}"),
            &format!("mscv_tls_nodes_{pid}"),
        ),
        nodes,
        _membership: membership,
    };
    std::fs::create_dir_all(&cluster.shm).unwrap();
    chown_to_containers(&cluster.shm);
    chown_to_containers(cluster.iox.path());

    let token = ok(&mut docker(&["swarm", "join-token", "-q", "worker"]));
    let mut worker_id = std::collections::BTreeMap::new();
    for w in WORKERS {
        ok(&mut wdocker(
            w,
            &[
                "swarm",
                "join",
                "--token",
                &token,
                "--advertise-addr",
                &cluster.nodes.addr(w),
                &format!("{}:2377", cluster.nodes.manager_addr()),
            ],
        ));
        let id = ok(&mut wdocker(w, &["info", "--format", "{{.Swarm.NodeID}}"]));
        worker_id.insert(w, id);
    }
    wait_until("three Ready nodes", Duration::from_secs(60), || {
        ok(&mut docker(&["node", "ls", "--format", "{{.Status}}"]))
            .lines()
            .filter(|s| *s == "Ready")
            .count()
            == 3
    });
    let w_of = |node: &str| {
        worker_id
            .iter()
            .find(|(_, id)| id.as_str() == node)
            .map_or("manager", |(w, _)| w)
            .to_string()
    };

    build_image(&image);
    let mut load_times = Vec::new();
    for w in WORKERS {
        load_times.push(load_image(w, &image));
    }
    eprintln!(
        "swarm nodes: 3 nodes up, image loaded into the workers in {:.1} s and {:.1} s ({:.0} s \
         since the start)",
        load_times[0].as_secs_f64(),
        load_times[1].as_secs_f64(),
        started.elapsed().as_secs_f64()
    );

    let (learner_port, replay_port) = (unused_port(), unused_port());
    ok(
        docker(&["stack", "deploy", "-c", "stack.yml", &cluster.stack])
            .current_dir(repo_root().join("deploy/swarm"))
            .env("MSCV_IMAGE", &image)
            .env("MSCV_SECRET", format!("mscv_token_nodes_{pid}"))
            .env("MSCV_TLS_SECRETS", format!("mscv_tls_nodes_{pid}"))
            .env("MSCV_ALGO", "trpo")
            .env("MSCV_PORT", learner_port.to_string())
            .env("MSCV_REPLAY_PORT", replay_port.to_string())
            .env("MSCV_IOX_DIR", cluster.iox.path())
            .env("MSCV_SHM_DIR", &cluster.shm)
            .env("MSCV_REMOTE_ACTOR_NODES", "node.role == worker"),
    );
    let remote = format!("{}_remote-actor", cluster.stack);
    ok(&mut docker(&[
        "service",
        "scale",
        "--detach",
        &format!("{remote}=2"),
    ]));
    let learner = Dial::tls(learner_port, cluster.secrets.ca_pem(), "localhost");
    let replay = Dial::tls(replay_port, cluster.secrets.ca_pem(), "localhost");
    let rt = runtime();
    let iteration = || learner_iteration(&rt, &learner).unwrap_or(0);
    let counts = || replay_actor_counts(&rt, &replay);
    // everything replay did with an actor's segments: accepted, refused (stale or otherwise), or
    // recognized as a copy
    let seen = |c: &[ActorCount], id: u32| {
        c.iter()
            .find(|a| a.id == id)
            .map_or(0, |a| a.segments + a.stale + a.refused + a.echoes)
    };

    // 1. every remote actor contributes, one on each worker
    eprintln!("swarm nodes: phase 1, remote actors on both workers");
    wait_until("the first iteration", Duration::from_secs(300), || {
        iteration() >= 1
    });
    wait_until(
        "both remote actors contributing",
        Duration::from_secs(180),
        || {
            let c = counts();
            segments_of(&c, 1001) > 0 && segments_of(&c, 1002) > 0
        },
    );
    let placed = running(&remote);
    let mut on: Vec<String> = placed.iter().map(|t| w_of(&t.node)).collect();
    on.sort();
    assert_eq!(
        on,
        ["w1", "w2"],
        "remote actors spread one per worker: {placed:?}"
    );
    for svc in ["learner", "replay", "model-trainer", "actor"] {
        // every task, finished ones included (a TRPO run's model trainer has nothing to do)
        let t = tasks(&format!("{}_{svc}", cluster.stack));
        assert!(
            !t.is_empty() && t.iter().all(|t| t.node == manager),
            "{svc} runs on the manager only: {t:?}"
        );
    }
    let c = counts();
    for id in [1001, 1002] {
        let a = c.iter().find(|a| a.id == id).unwrap();
        assert_eq!(a.transport, "grpc", "{a:?}");
    }
    let by_node: Vec<String> = placed
        .iter()
        .map(|t| {
            let id = 1000 + t.slot as u32;
            format!(
                "{} actor {id}: {} segments",
                w_of(&t.node),
                segments_of(&c, id)
            )
        })
        .collect();
    eprintln!("swarm nodes: {}", by_node.join("; "));

    // 2. rolling update to a new image, one task at a time, training going on
    eprintln!("swarm nodes: phase 2, rolling update of the remote actors");
    let mut build = docker(&["build", "-q", "-t", &rollout, "-"]);
    let mut child = build
        .stdin(Stdio::piped())
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    {
        use std::io::Write;
        let dockerfile = format!("FROM {image}\nLABEL mscv.rollout=\"{pid}\"\n");
        child
            .stdin
            .take()
            .unwrap()
            .write_all(dockerfile.as_bytes())
            .unwrap();
    }
    assert!(child.wait().unwrap().success(), "docker build {rollout}");
    for w in WORKERS {
        load_image(w, &rollout);
    }
    // iteration intervals from a little before the update to its end, timed by a thread of
    // their own (the waits below poll the swarm, too slowly to time ~1 s iterations)
    let clock = Clock::start(learner.clone());
    let base = iteration();
    wait_until(
        "two iterations before the update",
        Duration::from_secs(120),
        || iteration() >= base + 2,
    );
    let update_started = Instant::now();
    ok(&mut docker(&[
        "service",
        "update",
        "--detach",
        "--image",
        &rollout,
        "--update-parallelism",
        "1",
        "--update-delay",
        "5s",
        &remote,
    ]));
    let mut max_updating = 0;
    wait_until(
        "every remote actor on the new image",
        Duration::from_secs(240),
        || {
            let t = tasks(&remote);
            // stop-first, one at a time: never more than one slot without its running task
            let up = t
                .iter()
                .filter(|t| t.desired == "running" && t.state == "running")
                .count();
            max_updating = max_updating.max(2usize.saturating_sub(up));
            let new = t
                .iter()
                .filter(|t| t.state == "running" && t.desired == "running")
                .filter(|t| t.image.starts_with(&rollout))
                .count();
            let state = ok(&mut docker(&[
                "service",
                "inspect",
                "--format",
                "{{if .UpdateStatus}}{{.UpdateStatus.State}}{{end}}",
                &remote,
            ]));
            assert!(
                !state.contains("rollback") && !state.contains("paused"),
                "the update went wrong: {state}"
            );
            new == 2 && state == "completed"
        },
    );
    let update_took = update_started.elapsed();
    let ids_now: Vec<u32> = running(&remote)
        .iter()
        .map(|t| 1000 + t.slot as u32)
        .collect();
    let at_update_end = counts();
    wait_until(
        "the updated remote actors contributing",
        Duration::from_secs(120),
        || {
            let c = counts();
            ids_now
                .iter()
                .all(|&id| segments_of(&c, id) > segments_of(&at_update_end, id))
        },
    );
    let update_ended = Instant::now();
    let last = iteration();
    wait_until(
        "two iterations after the update",
        Duration::from_secs(120),
        || iteration() >= last + 2,
    );
    let ticks = clock.stop();
    // each iteration's wait (a poll that sees several at once shares the time out); the first
    // tick is when the clock started, not when an iteration ended. Every eval_every-th iteration
    // also evaluates the policy after its count went up, so the next one waits on that rather
    // than on the actors: those are compared among themselves.
    let eval_every = eval_every();
    let evaluates = |from: u64, to: u64| {
        eval_every > 0 && (from + 1..=to).any(|i| i > 1 && (i - 1) % eval_every == 0)
    };
    let intervals: Vec<(Instant, u64, bool, f64)> = ticks
        .windows(2)
        .skip(1)
        .map(|p| {
            let (from, to) = (p[0].1, p[1].1);
            let wait = (p[1].0 - p[0].0).as_secs_f64() / (to - from) as f64;
            (p[1].0, to, evaluates(from, to), wait)
        })
        .collect();
    let mut checked = Vec::new();
    for kind in [false, true] {
        let all: Vec<f64> = intervals
            .iter()
            .filter(|i| i.2 == kind)
            .map(|i| i.3)
            .collect();
        if all.is_empty() {
            continue;
        }
        let med = median(&all);
        let during: Vec<(u64, f64)> = intervals
            .iter()
            .filter(|i| i.2 == kind)
            .filter(|i| i.0 > update_started && i.0 <= update_ended + Duration::from_secs(1))
            .map(|i| (i.1, i.3))
            .collect();
        let max = during.iter().map(|d| d.1).fold(0.0, f64::max);
        checked.push((kind, med, max, all, during));
    }
    let plain = &checked[0];
    assert!(
        !plain.0 && plain.3.len() >= 4,
        "too few iterations to time: {ticks:?}"
    );
    let (med, max) = (plain.1, plain.2);
    eprintln!(
        "swarm nodes: rolling update of 2 tasks took {:.1} s (at most {max_updating} slot down \
         at a time); iteration intervals {med:.2} s median, {max:.2} s at most while updating \
         ({:.2}x){}; iterations {} -> {}",
        update_took.as_secs_f64(),
        max / med,
        checked
            .get(1)
            .map(|e| format!(
                "; after an evaluation (every {eval_every}th) {:.2} s median, {:.2} s at most",
                e.1, e.2
            ))
            .unwrap_or_default(),
        ticks[0].1,
        ticks.last().unwrap().1
    );
    for (kind, med, max, all, during) in &checked {
        let what = if *kind { "an evaluation's" } else { "an" };
        assert!(
            *max <= 2.0 * med,
            "{what} iteration waited {max:.2} s during the rolling update, over twice the \
             median {med:.2} s: (iteration, s) during it {during:?}; all {all:?}"
        );
    }
    assert!(max_updating <= 1, "more than one task updated at a time");

    // 3. node loss: w1 dies; its actor runs again on w2 and contributes
    eprintln!("swarm nodes: phase 3, losing worker w1");
    let on_w1: Vec<Task> = running(&remote)
        .into_iter()
        .filter(|t| w_of(&t.node) == "w1")
        .collect();
    assert_eq!(on_w1.len(), 1, "one remote actor on w1: {on_w1:?}");
    let lost_slot = on_w1[0].slot;
    let lost_actor = 1000 + lost_slot as u32;
    let before_loss = counts();
    let iteration_at_loss = iteration();
    // a dead machine is silent on the wire (no resets) and runs nothing any more
    cmd_ok("ip", &["link", "set", &host_if("w1"), "down"]);
    let lost_at = Instant::now();
    assert!(
        kill_node("w1", Duration::from_secs(20)),
        "w1's processes would not die: {:?}",
        node_pids("w1")
    );
    wait_until("the swarm to mark w1 down", Duration::from_secs(60), || {
        node_state(&worker_id["w1"]) == "down"
    });
    let marked_down = lost_at.elapsed();
    wait_until(
        "w1's remote actor running again on w2",
        Duration::from_secs(90),
        || {
            running(&remote)
                .iter()
                .any(|t| t.slot == lost_slot && w_of(&t.node) == "w2")
        },
    );
    let rescheduled = lost_at.elapsed();
    wait_until(
        "the rescheduled actor contributing",
        Duration::from_secs(90),
        || segments_of(&counts(), lost_actor) > segments_of(&before_loss, lost_actor),
    );
    let contributes_again = lost_at.elapsed();
    let iteration_after_loss = iteration();
    eprintln!(
        "swarm nodes: w1 lost: marked down after {:.1} s, its actor {lost_actor} running on w2 \
         after {:.1} s and contributing after {:.1} s; iterations {iteration_at_loss} -> \
         {iteration_after_loss} meanwhile",
        marked_down.as_secs_f64(),
        rescheduled.as_secs_f64(),
        contributes_again.as_secs_f64()
    );
    assert!(
        iteration_after_loss > iteration_at_loss,
        "training stopped when w1 was lost (iteration {iteration_at_loss})"
    );
    let lost = replay_lost_segments(&rt, &replay);
    assert_eq!(
        lost,
        Some(0),
        "replay saw sequence gaps after the node loss"
    );

    // 4. partition: w2's link down for 15 s; a cut link must not get it declared down
    eprintln!("swarm nodes: phase 4, cutting w2 off for {PARTITION:?}");
    ok(&mut docker(&[
        "swarm",
        "update",
        "--dispatcher-heartbeat",
        SLOW_HEARTBEAT,
    ]));
    // the new period reaches a node with its next heartbeat, at most one old period later; no
    // state shows that it has
    std::thread::sleep(Duration::from_secs(7));
    let cut_tasks: Vec<Task> = running(&remote);
    assert!(
        cut_tasks.iter().all(|t| w_of(&t.node) == "w2") && cut_tasks.len() == 2,
        "both remote actors on w2: {cut_tasks:?}"
    );
    let cut_ids: Vec<u32> = cut_tasks.iter().map(|t| 1000 + t.slot as u32).collect();
    let iteration_at_cut = iteration();
    cmd_ok("ip", &["link", "set", &host_if("w2"), "down"]);
    let down_at = Instant::now();
    std::thread::sleep(Duration::from_secs(3));
    // what was in flight when the link went has landed or is stuck; nothing more comes
    let during_cut = counts();
    std::thread::sleep(PARTITION.saturating_sub(down_at.elapsed()));
    let end_of_cut = counts();
    let iteration_at_up = iteration();
    cmd_ok("ip", &["link", "set", &host_if("w2"), "up"]);
    let up_at = Instant::now();
    for &id in &cut_ids {
        assert_eq!(
            seen(&end_of_cut, id),
            seen(&during_cut, id),
            "actor {id} delivered while its node was cut off"
        );
    }
    assert!(
        iteration_at_up > iteration_at_cut,
        "training stopped while w2 was cut off (iteration {iteration_at_cut})"
    );
    let mut back = Vec::new();
    for &id in &cut_ids {
        wait_until(
            &format!("actor {id} contributing again after the partition"),
            // 5 s here with the stack's 5 s keepalive pings; without them TCP's retransmission
            // backoff made it up to 52 s (deploy/README)
            Duration::from_secs(45),
            || segments_of(&counts(), id) > segments_of(&end_of_cut, id),
        );
        back.push((id, up_at.elapsed()));
    }
    let after_cut = counts();
    let same_tasks: Vec<String> = running(&remote).into_iter().map(|t| t.id).collect();
    for t in &cut_tasks {
        assert!(
            same_tasks.contains(&t.id),
            "the partition got {} rescheduled (w2 declared down?): {same_tasks:?}",
            t.id
        );
    }
    let stale_after: u64 = cut_ids
        .iter()
        .map(|&id| {
            let a = after_cut.iter().find(|a| a.id == id).unwrap();
            let b = end_of_cut.iter().find(|a| a.id == id);
            a.stale - b.map_or(0, |b| b.stale)
        })
        .sum();
    eprintln!(
        "swarm nodes: w2 cut off for {:.1} s, iterations {iteration_at_cut} -> \
         {iteration_at_up} meanwhile; contributing again after {}; {stale_after} segments \
         refused as stale since the link came back",
        (up_at - down_at).as_secs_f64(),
        back.iter()
            .map(|(id, t)| format!("{:.1} s (actor {id})", t.as_secs_f64()))
            .collect::<Vec<_>>()
            .join(", ")
    );

    // 5. the learner killed: the swarm restarts it and it resumes from its volume
    eprintln!("swarm nodes: phase 5, killing the learner");
    let volume = ok(&mut docker(&[
        "volume",
        "inspect",
        "--format",
        "{{.Mountpoint}}",
        &format!("{}_state", cluster.stack),
    ]));
    let run_dir = PathBuf::from(volume).join("learner");
    let container = ok(&mut docker(&[
        "ps",
        "-q",
        "--filter",
        &format!("name={}_learner.", cluster.stack),
    ]));
    // between two checkpoints (every 5 iterations), so that it has published versions its
    // checkpoint does not hold, which the actors still follow
    wait_until(
        "the learner 2 iterations past a checkpoint",
        Duration::from_secs(180),
        || latest_checkpoint(&run_dir).is_some_and(|c| iteration() >= c + 2),
    );
    let at_kill = learner_status(&rt, &learner).expect("the learner answers");
    let checkpoint = latest_checkpoint(&run_dir).unwrap();
    ok(&mut docker(&["kill", &container]));
    let iteration_at_kill = at_kill.iteration;
    let killed_at = Instant::now();
    let mut resumed_at = 0;
    wait_until(
        "the learner restarted and answering",
        Duration::from_secs(180),
        || {
            let new = run(&mut docker(&[
                "ps",
                "-q",
                "--filter",
                &format!("name={}_learner.", cluster.stack),
            ]));
            let new = String::from_utf8_lossy(&new.stdout).trim().to_string();
            if new.is_empty() || new == container {
                return false;
            }
            match learner_iteration(&rt, &learner) {
                Some(i) => {
                    resumed_at = i;
                    true
                }
                None => false,
            }
        },
    );
    let restarted = killed_at.elapsed();
    assert!(
        resumed_at >= checkpoint,
        "the restarted learner is at iteration {resumed_at}, behind its checkpoint {checkpoint} \
         (iteration {iteration_at_kill} when killed): it did not resume"
    );
    // the restarted learner's policy goes out under a version past every one the killed one
    // published, or the actors, which skip versions they have seen, keep acting with a policy
    // it no longer has and it waits for a batch of its version forever
    wait_until(
        "the restarted learner training on",
        Duration::from_secs(120),
        || iteration() >= resumed_at + 2,
    );
    let after = learner_status(&rt, &learner).expect("the learner answers");
    // versions and iterations went together until the kill; the ones published past the
    // checkpoint are skipped, not reused
    let lost = at_kill.policy_version.saturating_sub(checkpoint);
    assert!(
        after.policy_version >= after.iteration + if lost > 0 { lost + 1 } else { 0 },
        "the restarted learner publishes version {} at iteration {}: it reused versions {}-{} \
         that the killed one published past its checkpoint {checkpoint}",
        after.policy_version,
        after.iteration,
        checkpoint + 1,
        at_kill.policy_version
    );
    let steps = metric_steps(&run_dir);
    let expected: Vec<u64> = (1..=steps.len() as u64).collect();
    assert_eq!(
        steps, expected,
        "metrics.csv holds each iteration once, in order, across the restart"
    );
    eprintln!(
        "swarm nodes: learner killed at iteration {iteration_at_kill} (checkpoint {checkpoint}, \
         version {}, {lost} versions past the checkpoint), answering again after {:.1} s at iteration {resumed_at}, training on at \
         version {} (iteration {}); metrics.csv holds iterations 1-{}",
        at_kill.policy_version,
        restarted.as_secs_f64(),
        after.policy_version,
        after.iteration,
        steps.len()
    );

    // nothing accepted lost or counted twice, over everything above
    let stats = replay_stats(&rt, &replay).expect("replay answers");
    let per_actor = actor_counts(Some(&stats));
    let accepted: u64 = per_actor.iter().map(|a| a.segments).sum();
    assert_eq!(stats.lost_segments, 0, "sequence gaps: {stats:?}");
    assert_eq!(
        stats.accepted_segments, accepted,
        "replay's accepted segments against the sum of its actors' (a segment counted twice?)"
    );
    for a in &per_actor {
        assert_eq!(
            a.refused, 0,
            "segments refused for other reasons than staleness: {a:?}"
        );
    }
    let remote_summary: Vec<String> = per_actor
        .iter()
        .filter(|a| a.id > 1000)
        .map(|a| {
            format!(
                "actor {}: {} accepted, {} stale, {} echoes",
                a.id, a.segments, a.stale, a.echoes
            )
        })
        .collect();
    eprintln!(
        "swarm nodes: replay accepted {accepted} segments, lost 0; {}",
        remote_summary.join("; ")
    );

    drop(cluster);
    let left = String::from_utf8_lossy(
        &run(&mut docker(&[
            "info",
            "--format",
            "{{.Swarm.LocalNodeState}}",
        ]))
        .stdout,
    )
    .trim()
    .to_string();
    assert_eq!(left, "inactive", "the swarm was left");
    let leftover: Vec<String> = WORKERS
        .iter()
        .flat_map(|w| [data_root(w), exec_root(w)])
        .filter(|p| p.exists())
        .map(|p| p.display().to_string())
        .collect();
    assert!(leftover.is_empty(), "left behind: {leftover:?}");
    assert!(
        !cmd("ip", &["link", "show", BRIDGE]).status.success(),
        "the bridge {BRIDGE} is still there"
    );
    eprintln!(
        "swarm nodes: {:.0} s in all, set-up and clean-up included",
        started.elapsed().as_secs_f64()
    );
}
