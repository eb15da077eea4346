//! Following the learner's policy: `WatchPolicy`, each snapshot checked against the environment
//! and turned into a [`PolicyInference`] for the stepping thread.
//!
//! The watcher reconnects with backoff for as long as the actor runs, so the actor may start
//! before the learner and outlive a learner restart; meanwhile the stepping thread keeps acting
//! with the policy it has. A snapshot that does not fit the environment is refused with an error
//! and the current policy stays.

use mscv_algo::policy::PolicyInference;
use mscv_algo::probe::accept_policy;
use mscv_envs::EnvId;
use mscv_proto::client::{self, BearerToken};
use mscv_proto::v1;
use mscv_runtime::follow::{self, Follow};
use tokio::sync::watch;
use tracing::{error, info};

use crate::ActorError;
use crate::backoff::BackoffConfig;

/// Checks a snapshot message against the environment ([`accept_policy`], the one acceptance
/// path) and decodes it for acting. A refusal of any kind keeps the current policy.
pub fn accept(m: &v1::PolicySnapshot, env: EnvId) -> Result<PolicyInference, ActorError> {
    let bad = |why: String| ActorError::BadSnapshot {
        version: m.version,
        why,
    };
    let s = accept_policy(
        m.wire(),
        Some(env.name()),
        Some((env.obs_dim(), env.act_dim())),
    )
    .map_err(|r| bad(r.to_string()))?;
    PolicyInference::new(&s).map_err(|e| bad(e.to_string()))
}

/// Runs until aborted, sending every accepted policy to `tx`; opens the stream again whenever
/// `redial` is notified.
pub(crate) async fn watch(
    addr: String,
    token: BearerToken,
    reconnect: BackoffConfig,
    env: EnvId,
    tx: watch::Sender<Option<PolicyInference>>,
    redial: std::sync::Arc<tokio::sync::Notify>,
) {
    let how = Follow::new("policy", addr.clone(), reconnect).with_redial(redial);
    let followed = follow::follow(
        &how,
        None,
        |have| client::open_policies(&addr, token.clone(), have),
        |m: v1::PolicySnapshot| {
            let tx = &tx;
            async move {
                // decoding checksums and copies the weights: off the runtime
                let version = m.version;
                match tokio::task::spawn_blocking(move || accept(&m, env)).await {
                    Ok(Ok(p)) => {
                        info!(version, "policy received");
                        tx.send_replace(Some(p));
                    }
                    Ok(Err(e)) => {
                        error!(version, error = %e, "refusing policy, keeping the current one");
                    }
                    Err(e) => error!(version, error = %e, "policy decoding panicked"),
                }
                Ok::<(), std::convert::Infallible>(())
            }
        },
    )
    .await;
    // no stop and an infallible handler: it returns only if aborted
    let Ok(()) = followed;
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::DType;
    use mscv_algo::config::PolicyConfig;
    use mscv_algo::policy::GaussianPolicy;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn message(obs: usize, act: usize, version: u64) -> v1::PolicySnapshot {
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let p =
            GaussianPolicy::new(&PolicyConfig::default(), obs, act, DType::F32, &mut rng).unwrap();
        v1::PolicySnapshot {
            version,
            weights: p.snapshot(version).unwrap().to_bytes().into(),
            obs_dim: obs as u32,
            act_dim: act as u32,
            env_id: "Hopper-v5".into(),
            created_unix_ms: 0,
            incarnation: 0,
        }
    }

    #[test]
    fn a_snapshot_that_fits_the_environment_is_accepted() {
        let p = accept(&message(11, 3, 4), EnvId::Hopper).unwrap();
        assert_eq!((p.version(), p.obs_dim(), p.act_dim()), (4, 11, 3));
    }

    #[test]
    fn snapshots_that_do_not_fit_are_refused_with_a_reason() {
        let refused = |m: &v1::PolicySnapshot| match accept(m, EnvId::Hopper) {
            Err(ActorError::BadSnapshot { why, .. }) => why,
            other => panic!("accepted: {:?}", other.map(|p| p.version())),
        };
        // Walker2d's sizes, declared honestly
        let mut m = message(17, 6, 1);
        m.env_id = "Walker2d-v5".into();
        assert!(refused(&m).contains("Walker2d-v5"));
        m.env_id.clear();
        assert!(refused(&m).contains("obs 17/act 6"));
        // declared sizes that lie about the weights
        let mut m = message(17, 6, 1);
        (m.obs_dim, m.act_dim) = (11, 3);
        assert!(refused(&m).contains("weights (obs 17, act 6)"));
        let mut m = message(11, 3, 1);
        m.version = 2;
        assert!(refused(&m).contains("version 1"));
        let mut m = message(11, 3, 1);
        m.weights = b"not safetensors".to_vec().into();
        refused(&m);
    }
}
