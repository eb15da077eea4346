//! Sends the finite-but-absurd payloads of docs/FAULTS.md into a running cluster, as one
//! broken or hostile client holding the token would: a well-formed segment of the current
//! policy whose rewards are 1e30 (`Insert`), and three model snapshots built from the model
//! trainer's newest one (`PublishModel`): its reward head's bias set to 1e38, its value
//! network's output bias set to 1e15, and its value network removed. Each is for the batch the
//! learner waits for, so that it would be used if it were not refused. Prints each answer.
//!
//! `results/faults/poison-run.sh` runs it against `learner --actors 2` and compares the
//! iterations to Hopper's 2000 with an untouched run.
//!
//! ```text
//! cargo run --release -p mscv-harness --bin poison -- --learner 127.0.0.1:50051 \
//!     --replay 127.0.0.1:50052 --model 127.0.0.1:50053 --token "$MSCV_TOKEN"
//! ```

use clap::Parser;
use mscv_algo::{ModelSnapshot, ValueSnapshot};
use mscv_harness::poison::absurd_segment;
use mscv_proto::client::{self, BearerToken};
use mscv_proto::v1;

type Error = Box<dyn std::error::Error + Send + Sync>;

#[derive(Parser, Debug)]
#[command(about = "Sends finite-but-absurd payloads into a running cluster and prints the answers")]
struct Args {
    /// The learner's PolicyService (for its current version and dimensions).
    #[arg(long, default_value = "127.0.0.1:50051")]
    learner: String,
    /// Replay's ReplayService.
    #[arg(long, default_value = "127.0.0.1:50052")]
    replay: String,
    /// The model trainer's ModelService.
    #[arg(long, default_value = "127.0.0.1:50053")]
    model: String,
    /// The cluster's bearer token.
    #[arg(long, env = "MSCV_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// Steps in the learner's batch (the model snapshots claim to have seen that many).
    #[arg(long, default_value_t = 5000)]
    batch_steps: u64,
}

/// Prints a call's answer: what the server said, or the status it refused with.
macro_rules! answer {
    ($what:expr, $call:expr) => {
        match $call {
            Ok(r) => println!("{}: accepted: {:?}", $what, r.into_inner()),
            Err(s) => println!("{}: refused: {:?}: {}", $what, s.code(), s.message()),
        }
    };
}

#[tokio::main(flavor = "current_thread")]
async fn main() -> Result<(), Error> {
    let args = Args::parse();
    let token = BearerToken::new(args.token.as_deref())?;
    let mut learner = client::policy_client(client::connect(&args.learner).await?, token.clone());
    let mut replay = client::replay_client(client::connect(&args.replay).await?, token.clone());
    let mut models = client::model_client(client::connect(&args.model).await?, token);

    let status = learner.status(v1::StatusRequest {}).await?.into_inner();
    let policy = learner
        .get_policy(v1::GetPolicyRequest { version: None })
        .await?
        .into_inner();
    let (n, m) = (policy.obs_dim as usize, policy.act_dim as usize);
    let v = status.policy_version;
    println!(
        "learner at iteration {}, policy version {v}, obs {n}, act {m}",
        status.iteration
    );

    let segment = v1::Segment::from(&absurd_segment(v, n, m));
    answer!(
        format!("Insert of 8 steps of policy {v} with rewards of 1e30"),
        replay.insert(tokio_stream::iter(vec![segment])).await
    );
    let stats = replay.stats(v1::ReplayStatsRequest {}).await?.into_inner();
    println!(
        "replay rejections by reason: {:?}",
        stats.rejected_by_reason
    );

    type Poison = fn(&mut v1::ModelSnapshot) -> Result<(), Error>;
    let payloads: [(&str, Poison); 3] = [
        ("PublishModel, reward-head bias 1e38", |s| {
            let mut model = ModelSnapshot::from_bytes(&s.model)?;
            model
                .reward
                .biases
                .last_mut()
                .ok_or("model without layers")?[0] = 1e38;
            s.model = model.to_bytes().into();
            Ok(())
        }),
        ("PublishModel, value output bias 1e15", |s| {
            let mut value = ValueSnapshot::from_bytes(&s.value)?;
            value.net.biases.last_mut().ok_or("value without layers")?[0] = 1e15;
            s.value = value.to_bytes().into();
            Ok(())
        }),
        ("PublishModel, no value network", |s| {
            s.value = Default::default();
            Ok(())
        }),
    ];
    for (what, poison) in payloads {
        // the model trainer's newest, claiming to be trained for the batch the learner waits
        // for, under a version above anything the trainer publishes meanwhile (an external
        // publication moves its numbering on)
        let v = learner
            .status(v1::StatusRequest {})
            .await?
            .into_inner()
            .policy_version;
        let mut snapshot = models
            .get_model(v1::GetModelRequest { version: None })
            .await?
            .into_inner();
        snapshot.version += 1000;
        snapshot.policy_version_trained_against = v;
        snapshot.updates_since_batch = 1_000_000;
        snapshot.batch_steps_in_replay = args.batch_steps;
        poison(&mut snapshot)?;
        let request = v1::PublishModelRequest {
            snapshot: Some(snapshot),
        };
        answer!(
            format!("{what}, for policy {v}"),
            models.publish_model(request).await
        );
        // one at a time, so that the learner sees (and judges) each
        tokio::time::sleep(std::time::Duration::from_secs(2)).await;
    }
    let status = learner.status(v1::StatusRequest {}).await?.into_inner();
    println!(
        "learner now: iteration {}, models_refused {}, health {:?}, waiting_for {:?}",
        status.iteration, status.models_refused, status.health, status.waiting_for
    );
    Ok(())
}
