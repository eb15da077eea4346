//! Following the learner's policy versions: `WatchPolicy`, of which only the version is used, to
//! announce each version to the table. Reconnects with backoff for as long as the service runs,
//! so replay may start before the learner, and outlive a learner restart.

use std::sync::Arc;

use mscv_proto::client::{self, BearerToken};
use mscv_proto::v1;
use mscv_runtime::follow::{self, Follow};

use crate::backoff::BackoffConfig;
use crate::state::Shared;

pub(crate) async fn watch(
    addr: String,
    token: BearerToken,
    reconnect: BackoffConfig,
    shared: Arc<Shared>,
) {
    let how = Follow::new("policy versions", addr.clone(), reconnect);
    let followed = follow::follow(
        &how,
        None,
        |have| client::open_policies(&addr, token.clone(), have),
        |snapshot: v1::PolicySnapshot| {
            shared.announce(snapshot.version);
            std::future::ready(Ok::<(), std::convert::Infallible>(()))
        },
    )
    .await;
    // no stop and an infallible handler: it returns only if aborted
    let Ok(()) = followed;
}
