//! Hostile clients against a training `learner --actors 2`: every attack of
//! `mscv_harness::hostile` while the cluster trains, each refused with the code it should get,
//! and training going on through all of them with no honest actor's segment lost and memory
//! within bounds (docs/FAULTS.md, "Hostile clients"; their cost in iterations per minute:
//! docs/bench-hostile.md).

use std::net::IpAddr;
use std::time::Duration;

use mscv_harness::hostile::{self, Cluster, Guarded, Holder};
use mscv_tests::*;
use tonic::Code;

/// Another machine on the network, as far as the servers' per-address limits can tell.
const ELSEWHERE: &str = "127.0.0.2";

fn iteration(rt: &tokio::runtime::Runtime, c: &Cluster) -> u64 {
    rt.block_on(hostile::status(c)).map_or(0, |s| s.iteration)
}

/// Fails the test unless the learner completes `more` iterations within `within`: what "training
/// goes on" means here.
fn advances(rt: &tokio::runtime::Runtime, c: &Cluster, what: &str, more: u64, within: Duration) {
    let from = iteration(rt, c);
    wait_until(
        &format!("{more} more iterations after {what} (from {from})"),
        within,
        || iteration(rt, c) >= from + more,
    );
}

#[test]
fn a_training_cluster_refuses_every_hostile_client_and_trains_on() {
    let _one = one_cluster_at_a_time();
    let run = run_dir("hostile");
    let dir = run.path();
    let (learner_port, replay_port, model_port) = (unused_port(), unused_port(), unused_port());
    let config = tiny_config("mscv", 100_000, learner_port)
        .replace("replay_port = 0", &format!("replay_port = {replay_port}"))
        .replace("model_port = 0", &format!("model_port = {model_port}"))
        .replace("checkpoint_every = 1", "checkpoint_every = 50");
    let learner = start_learner(dir, &config, &["--actors", "2"]);
    let mut guard = KillOnDrop(Some(learner));
    let c = Cluster::local(dir, learner_port, replay_port, Some(model_port));
    let rt = runtime();
    wait_until("the first iteration", Duration::from_secs(180), || {
        iteration(&rt, &c) >= 1
    });
    let elsewhere: IpAddr = ELSEWHERE.parse().unwrap();

    // 1. every guarded rpc with every credential: strangers, forgers and credentials the server
    // does not hold UNAUTHENTICATED, other roles it knows PERMISSION_DENIED, the rpc's own roles
    // past the check (the service then refuses the empty request on its own terms, or answers)
    let matrix = rt.block_on(hostile::role_matrix(&c));
    for (rpc, holder, code, message) in &matrix {
        let want: &[Code] = match holder {
            Holder::Stranger | Holder::Forger => &[Code::Unauthenticated],
            h if rpc.for_holders().contains(h) => &[
                Code::Ok,
                Code::InvalidArgument,
                Code::FailedPrecondition,
                Code::Unavailable,
            ],
            h if rpc.known_to_server().contains(h) => &[Code::PermissionDenied],
            _ => &[Code::Unauthenticated],
        };
        assert!(
            want.contains(code),
            "{rpc:?} as {}: {code:?} {message:?}, want one of {want:?}",
            holder.name()
        );
    }
    assert_eq!(
        matrix.len(),
        Guarded::ALL.len() * Holder::ALL.len(),
        "every pair was tried"
    );

    // 2. a stranger's GetBatch loop starves nobody: every call refused, the learner goes on
    let flood = std::thread::scope(|s| {
        let f = s.spawn(|| {
            rt.block_on(hostile::getbatch_flood(
                &c,
                Holder::Stranger,
                Duration::from_secs(20),
            ))
        });
        advances(&rt, &c, "a GetBatch flood", 2, Duration::from_secs(120));
        f.join().unwrap()
    });
    // every call refused, or lost with a connection the server closed on the flooder
    assert!(flood.only_or_closed(Code::Unauthenticated), "{flood:?}");
    let remote = rt.block_on(hostile::getbatch_flood(
        &c,
        Holder::RemoteActor,
        Duration::from_secs(1),
    ));
    assert!(remote.only_or_closed(Code::PermissionDenied), "{remote:?}");

    // 3. a remote actor's token speaks for its own ids only: a segment under local actor 0's
    // id is refused whole, before it touches actor 0's stream
    let version = rt.block_on(hostile::status(&c)).unwrap().policy_version;
    let spoof = rt.block_on(hostile::insert_one(
        &c,
        Holder::RemoteActor,
        hostile::segment(version, 0, u64::MAX, 11, 3),
    ));
    let e = spoof.expect_err("a spoofed actor id is refused");
    assert_eq!(e.code(), Code::PermissionDenied, "{e:?}");
    assert!(e.message().contains("actor id 0"), "{}", e.message());

    // 3b. actor 0's own token cannot lock its stream out with a forged sequence number either:
    // a jump to 2^64 - 1 is refused and the real segments go on being taken
    let forged = rt
        .block_on(hostile::insert_one(
            &c,
            Holder::LocalActor,
            hostile::segment(version, 0, u64::MAX, 11, 3),
        ))
        .expect("the call is answered");
    assert_eq!(forged.accepted, 0, "{forged:?}");
    assert_eq!(
        forged.rejections.first().map(|r| r.code()),
        Some(mscv_proto::v1::RejectCode::SeqJump),
        "{forged:?}"
    );
    advances(
        &rt,
        &c,
        "a forged sequence number",
        1,
        Duration::from_secs(120),
    );

    // 3c. sampling: an answer beyond the cap is refused before anything is drawn, and a flood
    // of large calls from one address gets its share of places, the rest RESOURCE_EXHAUSTED,
    // while the model trainer (another address as far as replay can tell) and training go on
    let huge = rt.block_on(async {
        let ch = hostile::channel(&c.replay, None).await.unwrap();
        mscv_proto::client::replay_client(ch, c.bearer(Holder::Trainer))
            .sample_windows(mscv_proto::v1::SampleWindowsRequest {
                count: 4_000_000,
                k: 4,
                seed: Some(1),
                min_policy_version: None,
            })
            .await
    });
    let e = huge.expect_err("a 1.5 GB answer is refused");
    assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
    assert!(e.message().contains("max_answer_bytes"), "{}", e.message());
    // 12 calls for 14 MB answers each from one address that never reads them: 4 are taken
    // (replay's sampling.max_calls_per_client) and hold their answers, 8 are refused at once
    let request = prost::Message::encode_to_vec(&mscv_proto::v1::SampleWindowsRequest {
        count: 50_000,
        k: 4,
        seed: Some(2),
        min_policy_version: None,
    });
    let learner_pid = guard.0.as_ref().map_or(0, |l| l.id());
    let replay_pid = children_of(learner_pid)
        .into_iter()
        .find(|(_, comm)| comm == "replay")
        .map(|(pid, _)| pid);
    let rss_before = replay_pid.and_then(hostile::resident_bytes);
    let (sampling, rss_during) = std::thread::scope(|s| {
        let f = s.spawn(|| {
            rt.block_on(hostile::slow_readers(
                &c,
                hostile::RawCall {
                    addr: &c.replay,
                    path: "/mscv.v1.ReplayService/SampleWindows",
                    request,
                },
                Holder::Trainer,
                Some(elsewhere),
                12,
                Duration::from_secs(25),
            ))
        });
        advances(
            &rt,
            &c,
            "unread sampling answers",
            2,
            Duration::from_secs(120),
        );
        let rss = replay_pid.and_then(hostile::resident_bytes);
        (f.join().unwrap(), rss)
    });
    assert_eq!(sampling.count(Code::Ok), 4, "{sampling:?}");
    assert_eq!(sampling.count(Code::ResourceExhausted), 8, "{sampling:?}");
    assert!(
        sampling.messages["ResourceExhausted"].contains("sampling.max_calls_per_client"),
        "{sampling:?}"
    );
    if let (Some(before), Some(during)) = (rss_before, rss_during) {
        // four answers of 14 MB held, and their encoding: well within 2x of the idle process
        assert!(
            during < before * 2 + (64 << 20),
            "replay's resident memory {before} -> {during} bytes"
        );
    }

    // 3d. the model trainer's own credential cannot push the model version to 2^64 - 1 (after
    // which the trainer's next version would wrap to 0 and the learner skip every later model)
    let wrap = rt.block_on(hostile::republish_model(&c, Holder::Trainer, u64::MAX));
    let e = wrap.expect_err("version 2^64-1 is refused");
    assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
    assert!(
        e.message().contains("18446744073709551615"),
        "{}",
        e.message()
    );
    advances(&rt, &c, "a version of 2^64-1", 2, Duration::from_secs(120));

    // 3e. an Act flood (32 clients, 4096 rows each) is shed beyond Act's own limit and queue,
    // on Act's own threads: training's threads are not Act's, and training goes on
    let acts = std::thread::scope(|s| {
        let f = s.spawn(|| {
            rt.block_on(hostile::act_flood(
                &c,
                32,
                4096,
                11,
                Duration::from_secs(20),
            ))
        });
        advances(&rt, &c, "an Act flood", 1, Duration::from_secs(120));
        f.join().unwrap()
    });
    assert!(acts.count(Code::Ok) > 0, "{acts:?}");
    for code in [Code::Unknown, Code::Internal, Code::Unavailable] {
        assert_eq!(acts.count(code), 0, "{acts:?}");
    }

    // 4. connections: a flood of silent connections from another address is closed (its share
    // of connections, then each silent one after the first-byte timeout); the cluster's own
    // connections are untouched
    let (held, closed) = rt.block_on(hostile::silent_connections(
        &c.replay,
        elsewhere,
        300,
        Duration::from_secs(12),
    ));
    assert_eq!(
        held, 0,
        "silent connections still open after the first-byte timeout"
    );
    assert_eq!(closed, 300);
    advances(&rt, &c, "a connection flood", 1, Duration::from_secs(120));

    // 5. the honest actors lost nothing through all of it
    let stats = rt
        .block_on(hostile::replay_stats(&c))
        .expect("replay answers Stats");
    assert_eq!(stats.lost_segments, 0, "{stats:?}");
    for a in stats.actors.iter().filter(|a| a.actor_id < 2) {
        // actor 0's one refusal is the forged segment of 3b
        let forged = u64::from(a.actor_id == 0);
        assert_eq!(a.refused_segments, forged, "actor {}: {a:?}", a.actor_id);
        assert_eq!(a.echoed_segments, 0, "actor {}: {a:?}", a.actor_id);
    }
    assert_eq!(stats.rejected_by_reason["seq_jump"], 1, "{stats:?}");
    assert_eq!(stats.rejected_by_reason["out_of_order"], 0, "{stats:?}");

    if let Some(mut l) = guard.0.take() {
        terminate(l.id());
        let status = wait_exit(&mut l, dir, Duration::from_secs(60));
        assert!(
            status.success(),
            "{status}: {}",
            tail(&dir.join("learner.stderr"))
        );
    }
}

/// Stops the learner (and so its children) when the test fails half-way.
struct KillOnDrop(Option<std::process::Child>);

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        if let Some(c) = &mut self.0 {
            terminate(c.id());
            let _ = c.wait();
        }
    }
}
