//! Following the learner's policy versions: `WatchPolicy`, of which only the version is used, to
//! announce each version to the table. Reconnects with backoff for as long as the service runs,
//! so replay may start before the learner, and outlive a learner restart.

use std::sync::Arc;

use mscv_proto::client::{self, BearerToken};
use mscv_proto::v1::WatchPolicyRequest;
use tracing::{info, warn};

use crate::backoff::{Backoff, BackoffConfig, error_chain, status_chain};
use crate::state::Shared;

pub(crate) async fn watch(
    addr: String,
    token: BearerToken,
    reconnect: BackoffConfig,
    shared: Arc<Shared>,
) {
    let mut backoff = Backoff::new(reconnect);
    let mut have: Option<u64> = None;
    loop {
        let why = match client::connect(&addr).await {
            Err(e) => error_chain(&e),
            Ok(channel) => {
                let mut policy = client::policy_client(channel, token.clone());
                match policy
                    .watch_policy(WatchPolicyRequest { have_version: have })
                    .await
                {
                    Err(status) => status_chain(&status),
                    Ok(response) => {
                        info!(learner = %addr, have_version = ?have, "watching policy versions");
                        backoff.reset();
                        let mut stream = response.into_inner();
                        loop {
                            match stream.message().await {
                                Ok(Some(snapshot)) => {
                                    have = Some(snapshot.version);
                                    shared.announce(snapshot.version);
                                }
                                Ok(None) => break "stream ended".to_string(),
                                Err(status) => break status_chain(&status),
                            }
                        }
                    }
                }
            }
        };
        let delay = backoff.next_delay();
        warn!(
            learner = %addr,
            attempt = backoff.attempt(),
            retry_in_ms = delay.as_millis() as u64,
            error = %why,
            "learner not reachable, retrying"
        );
        tokio::time::sleep(delay).await;
    }
}
