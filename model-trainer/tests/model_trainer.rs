//! The model trainer over real gRPC on 127.0.0.1:0, against a small learner and a replay filled
//! with real Hopper rollouts (see `common`).

mod common;

use std::time::{Duration, Instant};

use candle_core::DType;
use common::*;
use mscv_algo::model::{DynamicsModel, ModelSnapshot as ModelWeights, ModelTrainer};
use mscv_algo::value::ValueSnapshot as ValueWeights;
use mscv_model_trainer::Error;
use mscv_proto::Bytes;
use mscv_proto::v1::{
    GetModelRequest, ModelSnapshot, PublishModelRequest, RollBackRequest, WatchModelRequest,
};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tonic::Code;

/// The multi-step loss (ALGORITHM.md, "Model training") of a published model on `windows`.
fn loss_of(s: &ModelSnapshot, windows: &mscv_types::WindowBatch) -> f64 {
    let weights = ModelWeights::from_bytes(&s.model).unwrap();
    let model = DynamicsModel::from_snapshot(&weights, DType::F32).unwrap();
    ModelTrainer::from_model(&tiny_algo(), model, 0)
        .unwrap()
        .loss(windows)
        .unwrap()
        .loss
}

fn model_updates(s: &ModelSnapshot) -> u64 {
    ModelWeights::from_bytes(&s.model).unwrap().version
}

/// The thread ids of this process's training threads (named "model-trainer" by `run`), of
/// every test running: a dropped `run` leaves its thread to stop by itself, and only the
/// kernel's list of threads says when it has.
fn training_threads() -> std::collections::HashSet<u32> {
    std::fs::read_dir("/proc/self/task")
        .unwrap()
        .filter_map(|e| {
            let e = e.ok()?;
            let name = std::fs::read_to_string(e.path().join("comm")).ok()?;
            if name.trim_end() != "model-trainer" {
                return None;
            }
            e.file_name().to_str()?.parse().ok()
        })
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn waits_for_replay_then_trains_and_publishes_increasing_decodable_snapshots() {
    let p0 = policy(0, 1);
    let (_learner, replay, l, r) = serve_stand_ins(&p0).await;
    let trainer = start_trainer(tiny_config(&l.addr, &r.addr)).await;
    let mut client = trainer.client(None).await;

    // nothing before replay has data: three polls of replay's Stats and still no model
    until("three Stats polls", Duration::from_secs(10), || {
        replay
            .stats_calls
            .load(std::sync::atomic::Ordering::Relaxed)
            >= 3
    })
    .await;
    let err = client
        .get_model(GetModelRequest { version: None })
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::Unavailable, "{err:?}");
    // it polls Stats while replay is short of min_replay_steps, and samples nothing
    assert_eq!(
        replay
            .window_calls
            .load(std::sync::atomic::Ordering::Relaxed),
        0
    );

    let data = rollouts(&p0, 3000, 7, 0);
    replay.insert(0, data.clone());
    // held-out windows from other rollouts of the same policy, to measure the loss on
    let mut held_out = mscv_replay::Replay::new(mscv_replay::ReplayConfig::new(OBS, ACT)).unwrap();
    for s in rollouts(&p0, 1000, 99, 5) {
        held_out.insert(s).unwrap();
    }
    let windows = held_out
        .sample_windows(4, 512, &mut ChaCha8Rng::seed_from_u64(3))
        .unwrap();

    let got = watch_until(&mut client, Duration::from_secs(40), |got| {
        got.last().is_some_and(|s| model_updates(s) >= 800)
    })
    .await;
    // versions count from 1; the watch may connect after the first ones went out (model-only
    // pretraining is quick here), so version 1 is asked for by number
    let first = client
        .get_model(GetModelRequest { version: Some(1) })
        .await
        .unwrap()
        .into_inner();
    assert!(got[0].version >= 1);
    assert!(
        model_updates(&first) >= 40,
        "the first snapshot comes after pretraining, got {} updates",
        model_updates(&first)
    );
    let first = &first;
    for pair in got.windows(2) {
        assert!(pair[1].version > pair[0].version);
        assert!(model_updates(&pair[1]) >= model_updates(&pair[0]));
    }
    for s in std::iter::once(first).chain(&got) {
        assert_eq!((s.obs_dim, s.act_dim), (OBS as u32, ACT as u32));
        assert_eq!(s.policy_version_trained_against, 0);
        assert!(s.created_unix_ms > 0);
        // the losses are those of the updates counted toward the batch: none before any
        assert_eq!(
            s.model_loss.is_some(),
            s.updates_since_batch > 0,
            "version {}: model loss {:?} after {} counted updates",
            s.version,
            s.model_loss,
            s.updates_since_batch
        );
        assert!(s.model_loss.is_none_or(|l| l.is_finite() && l > 0.0));
        assert!(s.value_loss.is_none_or(f64::is_finite));
        assert!(
            s.value_ess_fraction
                .is_none_or(|f| f > 0.0 && f <= 1.0 + 1e-9)
        );
        let v = ValueWeights::from_bytes(&s.value).unwrap();
        assert_eq!(v.net.input_dim(), OBS);
    }
    let last = got.last().unwrap();
    // the gate counts the updates since pretraining ended (the value function trains only
    // then), for policy 0 whose batch was in replay all along: all but the few on data
    // prefetched before the trainer had seen that batch
    let pretrain = tiny_algo().model.pretrain_steps as u64;
    let after_pretraining = model_updates(last) - pretrain;
    let prefetched = 2 * mscv_model_trainer::Config::default().prefetch as u64 + 2;
    assert!(
        last.updates_since_batch <= after_pretraining
            && last.updates_since_batch + prefetched >= after_pretraining,
        "{} counted of {after_pretraining}",
        last.updates_since_batch
    );

    let untrained = {
        let fresh = ModelTrainer::new(&tiny_algo(), OBS, ACT, DType::F32, 0).unwrap();
        let mut s = first.clone();
        s.model = Bytes::from(fresh.model().snapshot(0).unwrap().to_bytes());
        loss_of(&s, &windows)
    };
    let (l_first, l_last) = (loss_of(first, &windows), loss_of(last, &windows));
    eprintln!(
        "held-out model loss: untrained {untrained:.4}, first snapshot {l_first:.4}, after {} updates {l_last:.4}",
        model_updates(last)
    );
    assert!(l_first < untrained, "pretraining lowers the loss");
    assert!(l_last < 0.7 * l_first, "training lowers the loss further");

    // GetModel: the newest, a retained version, and an unknown one
    let newest = client
        .get_model(GetModelRequest { version: None })
        .await
        .unwrap()
        .into_inner();
    assert!(newest.version >= last.version);
    let err = client
        .get_model(GetModelRequest {
            version: Some(1_000_000),
        })
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::NotFound);

    let took = Instant::now();
    trainer.shut_down().await;
    eprintln!("shutdown took {:?}", took.elapsed());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_gate_counts_from_the_new_batch_in_replay_not_from_the_new_policy() {
    let p0 = policy(0, 2);
    let (learner, replay, l, r) = serve_stand_ins(&p0).await;
    replay.insert(0, rollouts(&p0, 2000, 11, 0));
    let mut config = tiny_config(&l.addr, &r.addr);
    config.min_model_updates = 60;
    config.publish_every = 50;
    let min = config.min_model_updates;
    let trainer = start_trainer(config).await;
    let mut client = trainer.client(None).await;

    let before = watch_until(&mut client, Duration::from_secs(30), |got| {
        got.iter().any(|s| s.updates_since_batch >= 200)
    })
    .await;
    assert!(before.iter().all(|s| s.policy_version_trained_against == 0));
    let at_policy = model_updates(before.last().unwrap());

    // policy 1 is out, but none of its steps is in replay: 150 more updates, and every snapshot
    // still counts for batch 0 (Algorithm 1 trains on batch v after it is collected)
    let p1 = policy(1, 2);
    learner.publish(wire_policy(&p1, "Hopper-v5"));
    let waiting = watch_until(&mut client, Duration::from_secs(30), |got| {
        got.last()
            .is_some_and(|s| model_updates(s) >= at_policy + 150)
    })
    .await;
    for s in &waiting {
        assert_eq!(
            (
                s.policy_version_trained_against,
                s.batch_steps_in_replay >= 500
            ),
            (0, true),
            "snapshot {} counts for a batch replay does not hold",
            s.version
        );
    }

    replay.insert(1, rollouts(&p1, 500, 12, 1));
    let after = watch_until(&mut client, Duration::from_secs(30), |got| {
        got.iter()
            .any(|s| s.policy_version_trained_against == 1 && s.updates_since_batch >= min)
    })
    .await;
    let v1: Vec<&ModelSnapshot> = after
        .iter()
        .filter(|s| s.policy_version_trained_against == 1)
        .collect();
    for s in &v1 {
        assert!(s.batch_steps_in_replay >= 500, "{s:?}");
    }
    // the snapshot published when batch 1's gate opened: exactly `min` counted updates after
    // its steps were in replay (periodic ones before it have fewer)
    let opened = v1.iter().find(|s| s.updates_since_batch >= min).unwrap();
    assert_eq!(
        opened.updates_since_batch,
        min,
        "{:?}",
        v1.iter().map(|s| s.updates_since_batch).collect::<Vec<_>>()
    );
    // and the model made more updates than it counted: the ones before the batch, and those on
    // data prefetched before it, do not count
    let last0 = waiting.last().unwrap();
    assert!(model_updates(opened) - model_updates(last0) >= min);
    trainer.shut_down().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_budget_that_follows_the_need_opens_the_gate_once_the_model_stops_improving() {
    let p0 = policy(0, 2);
    let (learner, replay, l, r) = serve_stand_ins(&p0).await;
    replay.insert(0, rollouts(&p0, 2000, 11, 0));
    let mut config = tiny_config(&l.addr, &r.addr);
    // a cap the model's steps never reach in this test (the value's 3 x 200 steps are done
    // alone once the model stopped improving): only the held-out checks can open the gate
    config.min_model_updates = 200;
    // a loose tolerance, so that the checks go stale within a few of them
    let need = mscv_replay::Convergence {
        min_updates: 15,
        check_every: 5,
        patience: 2,
        tolerance: 0.5,
        holdout_windows: 64,
    };
    config.until_converged = Some(need);
    let trainer = start_trainer(config).await;
    let mut client = trainer.client(None).await;
    let opened_for = |v: u64| {
        move |got: &[ModelSnapshot]| {
            got.iter()
                .any(|s| s.policy_version_trained_against == v && s.converged)
        }
    };
    let got = watch_until(&mut client, Duration::from_secs(60), opened_for(0)).await;
    let open = got.iter().find(|s| s.converged).unwrap();
    assert!(
        (need.min_updates..200).contains(&open.updates_since_batch),
        "opened after {} updates, the floor is {}",
        open.updates_since_batch,
        need.min_updates
    );
    assert!(
        got.iter()
            .filter(|s| s.updates_since_batch < need.min_updates)
            .all(|s| !s.converged),
        "never under the floor"
    );

    // the next batch starts over: held-out windows of its own, a gate closed until they stop
    // improving too
    let p1 = policy(1, 2);
    learner.publish(wire_policy(&p1, "Hopper-v5"));
    replay.insert(1, rollouts(&p1, 500, 12, 1));
    let got = watch_until(&mut client, Duration::from_secs(60), opened_for(1)).await;
    let v1: Vec<&ModelSnapshot> = got
        .iter()
        .filter(|s| s.policy_version_trained_against == 1)
        .collect();
    let open = v1.iter().find(|s| s.converged).unwrap();
    assert!(open.batch_steps_in_replay >= 500, "{open:?}");
    assert!(open.updates_since_batch >= need.min_updates, "{open:?}");
    assert!(
        v1.iter()
            .take_while(|s| !s.converged)
            .all(|s| s.updates_since_batch < open.updates_since_batch),
        "the gate opens once per batch, at the first stale run of checks"
    );
    trainer.shut_down().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn follows_the_learner_across_a_learner_restart() {
    let p0 = policy(0, 8);
    let first = TestLearner::new();
    first.publish(wire_policy(&p0, "Hopper-v5"));
    let replay = TestReplay::new();
    replay.insert(0, rollouts(&p0, 1000, 41, 0));
    let l = serve_learner(first.clone()).await;
    let r = serve_replay(replay.clone()).await;
    let trainer = start_trainer(tiny_config(&l.addr, &r.addr)).await;
    let mut client = trainer.client(None).await;
    watch_until(&mut client, Duration::from_secs(30), |g| !g.is_empty()).await;

    // the learner goes away; a new learner process comes up on the same address with policy 1
    let port: u16 = l.addr.rsplit(':').next().unwrap().parse().unwrap();
    first.close_streams();
    drop(l);
    // the first learner's server lets go of the port once it has shut down
    mscv_test_kit::wait_until_async(
        "the first learner's port to be free",
        Duration::from_secs(10),
        async || std::net::TcpListener::bind(("127.0.0.1", port)).is_ok(),
    )
    .await;
    let p1 = policy(1, 8);
    let second = TestLearner::new();
    second.publish(wire_policy(&p1, "Hopper-v5"));
    let _l = serve_learner_on(second, port).await;
    // its batch: the count for it starts once replay holds it
    replay.insert(1, rollouts(&p1, 1000, 42, 1));
    let got = watch_until(&mut client, Duration::from_secs(30), |g| {
        g.iter().any(|s| s.policy_version_trained_against == 1)
    })
    .await;
    assert!(got.iter().any(|s| s.policy_version_trained_against == 1));
    trainer.shut_down().await;
}

fn valid_snapshot(version: u64) -> ModelSnapshot {
    let t = ModelTrainer::new(&tiny_algo(), OBS, ACT, DType::F32, 5).unwrap();
    let v = mscv_algo::ValueTrainer::new(&tiny_algo(), OBS, DType::F32, 6).unwrap();
    ModelSnapshot {
        version,
        policy_version_trained_against: 0,
        updates_since_batch: 0,
        model: Bytes::from(t.model().snapshot(0).unwrap().to_bytes()),
        value: Bytes::from(v.value().snapshot(0).unwrap().to_bytes()),
        obs_dim: OBS as u32,
        act_dim: ACT as u32,
        created_unix_ms: 1,
        model_loss: None,
        value_loss: None,
        batch_steps_in_replay: 0,
        value_ess_fraction: None,
        converged: false,
        incarnation: 0,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn publish_model_needs_the_token_and_reading_does_not() {
    // learner and replay unreachable: the trainer keeps retrying and still serves
    let (l, r) = (dead_addr().await, dead_addr().await);
    let mut config = tiny_config(&l, &r);
    config.token = Some("s3cret".into());
    let trainer = start_trainer(config).await;
    let mut open = trainer.client(None).await;
    let mut wrong = trainer.client(Some("guess")).await;
    let mut authed = trainer.client(Some("s3cret")).await;

    let err = open
        .get_model(GetModelRequest { version: None })
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::Unavailable);
    let publish = |v| PublishModelRequest {
        snapshot: Some(valid_snapshot(v)),
    };
    let err = open.publish_model(publish(7)).await.unwrap_err();
    assert_eq!(err.code(), Code::Unauthenticated);
    let err = wrong.publish_model(publish(7)).await.unwrap_err();
    assert_eq!(err.code(), Code::Unauthenticated);

    let mut garbage = valid_snapshot(7);
    garbage.model = Bytes::from_static(b"not safetensors");
    let err = authed
        .publish_model(PublishModelRequest {
            snapshot: Some(garbage),
        })
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument);
    let mut other_dims = valid_snapshot(7);
    other_dims.obs_dim = 17;
    let err = authed
        .publish_model(PublishModelRequest {
            snapshot: Some(other_dims),
        })
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument);

    // checksummed and well-formed, but numbers that would end the learner: refused by effect
    let t = ModelTrainer::new(&tiny_algo(), OBS, ACT, DType::F32, 5).unwrap();
    type Poison = fn(&mut ModelWeights);
    let poisons: [(&str, Poison); 3] = [
        ("NaN weight", |m| m.delta.weights[0][1] = f32::NAN),
        ("+inf bias", |m| m.reward.biases[0][0] = f32::INFINITY),
        ("1e30 weights", |m| {
            m.delta.weights.iter_mut().flatten().for_each(|w| *w = 1e30)
        }),
    ];
    for (what, poison) in poisons {
        let mut m = t.model().snapshot(0).unwrap();
        poison(&mut m);
        let mut bad = valid_snapshot(7);
        bad.model = Bytes::from(m.to_bytes());
        let err = authed
            .publish_model(PublishModelRequest {
                snapshot: Some(bad),
            })
            .await
            .unwrap_err();
        assert_eq!(err.code(), Code::InvalidArgument, "{what}: {err:?}");
        assert!(err.message().contains("model"), "{what}: {err:?}");
    }
    let v = mscv_algo::ValueTrainer::new(&tiny_algo(), OBS, DType::F32, 6).unwrap();
    let mut vs = v.value().snapshot(0).unwrap();
    vs.net.biases[0][0] = f32::NAN;
    let mut bad = valid_snapshot(7);
    bad.value = Bytes::from(vs.to_bytes());
    let err = authed
        .publish_model(PublishModelRequest {
            snapshot: Some(bad),
        })
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument, "{err:?}");
    assert!(err.message().contains("value"), "{err:?}");
    // a trainer that fits a value function takes no snapshot without one
    let mut no_value = valid_snapshot(7);
    no_value.value = Bytes::new();
    let err = authed
        .publish_model(PublishModelRequest {
            snapshot: Some(no_value),
        })
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument, "{err:?}");
    assert!(err.message().contains("empty"), "{err:?}");

    let mut stream = open
        .watch_model(WatchModelRequest { have_version: None })
        .await
        .unwrap()
        .into_inner();
    let v = authed
        .publish_model(publish(7))
        .await
        .unwrap()
        .into_inner()
        .version;
    assert_eq!(v, 7);
    let first = tokio::time::timeout(Duration::from_secs(5), stream.message())
        .await
        .unwrap()
        .unwrap()
        .unwrap();
    assert_eq!(first.version, 7);
    assert_eq!(
        open.get_model(GetModelRequest { version: None })
            .await
            .unwrap()
            .into_inner()
            .version,
        7
    );
    let err = authed.publish_model(publish(7)).await.unwrap_err();
    assert_eq!(err.code(), Code::AlreadyExists);
    let err = authed.publish_model(publish(3)).await.unwrap_err();
    assert_eq!(err.code(), Code::FailedPrecondition);
    // a version whose successor wraps would make every later one look old to the learner; one
    // far past the newest is no trainer's count: both refused, naming the version
    for v in [u64::MAX, 8 + (1 << 32)] {
        let err = authed.publish_model(publish(v)).await.unwrap_err();
        assert_eq!(err.code(), Code::InvalidArgument, "{v}: {err:?}");
        assert!(err.message().contains(&v.to_string()), "{v}: {err:?}");
    }
    // and nothing changed: the next version is still taken, under the trainer's incarnation
    assert_eq!(
        authed
            .publish_model(publish(8))
            .await
            .unwrap()
            .into_inner()
            .version,
        8
    );
    let newest = open
        .get_model(GetModelRequest { version: None })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(newest.version, 8);
    assert_ne!(newest.incarnation, 0);
    assert_eq!(newest.incarnation, first.incarnation);
    trainer.shut_down().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_rollback_trains_on_from_the_given_networks_and_needs_the_token() {
    let p0 = policy(0, 1);
    let (_learner, replay, l, r) = serve_stand_ins(&p0).await;
    let mut config = tiny_config(&l.addr, &r.addr);
    config.token = Some("s3cret".into());
    let trainer = start_trainer(config).await;
    let mut open = trainer.client(None).await;
    let mut authed = trainer.client(Some("s3cret")).await;
    let roll_back = |s: ModelSnapshot| RollBackRequest {
        snapshot: Some(s),
        reason: "a test".into(),
    };

    let err = open
        .roll_back(roll_back(valid_snapshot(0)))
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::Unauthenticated, "{err:?}");
    // nothing published yet: nothing trains that could be rolled back
    let err = authed
        .roll_back(roll_back(valid_snapshot(0)))
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::FailedPrecondition, "{err:?}");

    replay.insert(0, rollouts(&p0, 3000, 7, 0));
    let before = watch_until(&mut open, Duration::from_secs(40), |got| {
        got.last().is_some_and(|s| model_updates(s) >= 200)
    })
    .await;
    let before = before.last().unwrap().clone();

    // what PublishModel refuses, RollBack refuses too, and the trainer trains on
    let mut garbage = valid_snapshot(0);
    garbage.model = Bytes::from_static(b"not safetensors");
    let mut no_value = valid_snapshot(0);
    no_value.value = Bytes::new();
    let mut other_dims = valid_snapshot(0);
    other_dims.obs_dim = 17;
    // finite, so it passes validation by effect, but it imagines rewards of ~1e38: judged
    // against the data the trainer samples, as the learner judges against its batch
    let mut absurd = valid_snapshot(0);
    let mut m = ModelWeights::from_bytes(&absurd.model).unwrap();
    m.reward.biases.last_mut().unwrap()[0] = 1e38;
    absurd.model = Bytes::from(m.to_bytes());
    let absurd_for_publish = absurd.clone();
    for (what, bad, words) in [
        ("garbage", garbage, "model"),
        ("no value", no_value, "empty"),
        ("other dims", other_dims, "obs_dim"),
        ("reward bias 1e38", absurd, "imagines reward"),
    ] {
        let err = authed.roll_back(roll_back(bad)).await.unwrap_err();
        assert_eq!(err.code(), Code::InvalidArgument, "{what}: {err:?}");
        assert!(err.message().contains(words), "{what}: {err:?}");
    }
    // PublishModel judges against the same data, once the trainer has trained on some
    let mut published = absurd_for_publish;
    published.version = before.version + 100;
    let err = authed
        .publish_model(PublishModelRequest {
            snapshot: Some(published),
        })
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument, "{err:?}");
    assert!(err.message().contains("imagines reward"), "{err:?}");

    // networks unlike the trainer's own: published as they are, under the next version
    let good = valid_snapshot(0);
    let version = authed
        .roll_back(roll_back(good.clone()))
        .await
        .unwrap()
        .into_inner()
        .version;
    assert!(
        version > before.version,
        "{version} after {}",
        before.version
    );
    let restored = open
        .get_model(GetModelRequest {
            version: Some(version),
        })
        .await
        .unwrap()
        .into_inner();
    let (sent_m, got_m) = (
        ModelWeights::from_bytes(&good.model).unwrap(),
        ModelWeights::from_bytes(&restored.model).unwrap(),
    );
    assert_eq!(
        (
            &sent_m.delta,
            &sent_m.reward,
            &sent_m.obs_norm,
            &sent_m.delta_norm
        ),
        (
            &got_m.delta,
            &got_m.reward,
            &got_m.obs_norm,
            &got_m.delta_norm
        ),
        "the published model is the one sent"
    );
    let (sent_v, got_v) = (
        ValueWeights::from_bytes(&good.value).unwrap(),
        ValueWeights::from_bytes(&restored.value).unwrap(),
    );
    assert_eq!(
        (
            &sent_v.net,
            &sent_v.target,
            &sent_v.obs_norm,
            &sent_v.ret_norm
        ),
        (&got_v.net, &got_v.target, &got_v.obs_norm, &got_v.ret_norm),
        "the published value function is the one sent"
    );
    // the update count goes on, the batch's count restarts with the restored networks
    assert!(model_updates(&restored) >= model_updates(&before));
    assert!(
        restored.updates_since_batch < before.updates_since_batch.max(1),
        "{} counted after the rollback, {} before",
        restored.updates_since_batch,
        before.updates_since_batch
    );
    // and training goes on from them
    let after = watch_until(&mut open, Duration::from_secs(40), |got| {
        got.last()
            .is_some_and(|s| model_updates(s) >= model_updates(&restored) + 100)
    })
    .await;
    let after = after.last().unwrap();
    assert!(after.version > version);
    assert_ne!(
        ModelWeights::from_bytes(&after.model).unwrap().delta,
        sent_m.delta,
        "trained on from the restored networks"
    );
    trainer.shut_down().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_policy_of_other_dimensions_stops_it_with_an_error() {
    let learner = TestLearner::new();
    // unlabelled, so that the sizes are what refuses it (a Walker2d label would be refused as
    // another task first)
    let mut walker = wire_policy(&policy(0, 3), "");
    walker.obs_dim = 17;
    walker.act_dim = 6;
    learner.publish(walker);
    let l = serve_learner(learner).await;
    let r = dead_addr().await;
    let trainer = start_trainer(tiny_config(&l.addr, &r)).await;
    let out = tokio::time::timeout(Duration::from_secs(10), trainer.handle)
        .await
        .expect("run returns")
        .unwrap();
    assert!(
        matches!(out, Err(Error::DimMismatch { what: "policy", .. })),
        "{out:?}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn restarting_resumes_from_its_checkpoint() {
    let p0 = policy(0, 4);
    let (_learner, replay, l, r) = serve_stand_ins(&p0).await;
    replay.insert(0, rollouts(&p0, 2000, 21, 0));
    let tmp = temp_dir("resume");
    let dir = tmp.path().to_path_buf();
    let mut config = tiny_config(&l.addr, &r.addr);
    config.checkpoint_dir = Some(dir.clone());
    config.checkpoint_every = 50;
    // long enough that a restart which pretrained again would be seen
    config.algorithm.model.pretrain_steps = 200;

    // first run: stopped cleanly, which writes a final checkpoint
    let trainer = start_trainer(config.clone()).await;
    let mut client = trainer.client(None).await;
    let run1 = watch_until(&mut client, Duration::from_secs(30), |got| {
        got.last().is_some_and(|s| model_updates(s) >= 300)
    })
    .await;
    trainer.shut_down().await;
    for f in [
        "model-trainer.safetensors",
        "value-trainer.safetensors",
        "state.json",
    ] {
        assert!(dir.join(f).exists(), "{f} written");
    }
    let state: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("state.json")).unwrap()).unwrap();
    let last1 = run1.last().unwrap();
    // pretraining trains the model alone; every later update came with
    // value_steps_per_model_step value steps
    let saved = mscv_model_trainer::checkpoint::CheckpointDir::open(&dir)
        .unwrap()
        .load(&config.algorithm, DType::F32)
        .unwrap();
    let (model_steps, value_steps) = (saved.model.unwrap().updates, saved.value.unwrap().updates);
    let per = config.value_steps_per_model_step as u64;
    let after = model_steps - config.algorithm.model.pretrain_steps as u64;
    assert_eq!(
        value_steps,
        after * per,
        "{value_steps} value steps for {after} model updates after pretraining at {per} per update"
    );
    assert!(state["snapshot_version"].as_u64().unwrap() >= last1.version);

    // second run: resumes, publishes the resumed model at once (a fresh start would first
    // pretrain 200 updates and publish at exactly 200), versions continue
    let before = training_threads();
    let trainer = start_trainer(config.clone()).await;
    let mut client = trainer.client(None).await;
    let started = Instant::now();
    let run2 = watch_until(&mut client, Duration::from_secs(30), |got| got.len() >= 3).await;
    let first2 = &run2[0];
    // the same trainer resumed: its incarnation is kept, so the learner compares its versions
    assert_ne!(last1.incarnation, 0);
    assert_eq!(state["incarnation"].as_u64(), Some(last1.incarnation));
    assert!(run2.iter().all(|s| s.incarnation == last1.incarnation));
    assert!(
        first2.version > last1.version,
        "{} after {}",
        first2.version,
        last1.version
    );
    assert!(
        model_updates(first2) >= model_updates(last1),
        "resumed at {} updates, the first run reached {}",
        model_updates(first2),
        model_updates(last1)
    );
    eprintln!("first snapshot after restart in {:?}", started.elapsed());

    // third run after the second is dropped mid-training, as a killed process would be
    let last2 = run2.last().unwrap().clone();
    // the training threads that started with the second run: its own, and any another test
    // started meanwhile (the set is only ever too large, which makes the wait longer)
    let second: Vec<u32> = training_threads().difference(&before).copied().collect();
    assert!(!second.is_empty(), "the second run's training thread runs");
    trainer.handle.abort();
    drop(client);
    // the dropped run's training thread stops by itself and writes a final checkpoint: the next
    // run must not start while it still writes the same files
    mscv_test_kit::wait_until_async(
        "the dropped run's training thread to end",
        Duration::from_secs(60),
        async || {
            second
                .iter()
                .all(|tid| !std::path::Path::new(&format!("/proc/self/task/{tid}")).exists())
        },
    )
    .await;
    let trainer = start_trainer(config).await;
    let mut client = trainer.client(None).await;
    let run3 = watch_until(&mut client, Duration::from_secs(30), |got| !got.is_empty()).await;
    assert!(run3[0].version > last2.version);
    assert!(model_updates(&run3[0]) >= 200, "still pretrained");
    assert!(model_updates(&run3[0]) >= model_updates(&run2[0]));
    trainer.shut_down().await;
}

/// Updates per second with the paper's network sizes (model 2x200, value 64x64, minibatches of
/// 256, K = 4), from the model update counts and times of two snapshots 10 s apart. A
/// measurement, not a check: `cargo test -p mscv-model-trainer -- --ignored --nocapture`.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[ignore]
async fn throughput_with_the_papers_networks() {
    let p0 = policy(0, 6);
    let (_learner, replay, l, r) = serve_stand_ins(&p0).await;
    replay.insert(0, rollouts(&p0, 10_000, 31, 0));
    for train_value in [true, false] {
        let mut config = tiny_config(&l.addr, &r.addr);
        config.algorithm = mscv_algo::AlgoConfig::default();
        config.algorithm.model.pretrain_steps = 50;
        config.publish_every = 50;
        config.log_every_secs = 5.0;
        config.train_value = train_value;
        let trainer = start_trainer(config).await;
        let mut client = trainer.client(None).await;
        let warm = watch_until(&mut client, Duration::from_secs(60), |g| !g.is_empty()).await;
        let a = warm.last().unwrap().clone();
        // not a wait for a condition: the interval the rate is measured over
        tokio::time::sleep(Duration::from_secs(10)).await;
        let b = client
            .get_model(GetModelRequest { version: None })
            .await
            .unwrap()
            .into_inner();
        let secs = (b.created_unix_ms - a.created_unix_ms) as f64 / 1000.0;
        let ups = (model_updates(&b) - model_updates(&a)) as f64 / secs;
        eprintln!("train_value {train_value}: {ups:.1} updates/s over {secs:.1} s");
        trainer.shut_down().await;
    }
}
