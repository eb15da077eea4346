//! Reading a replay service's Stats from a test, once or until a condition holds.

use std::time::Duration;

use mscv_proto::client::ReplayClient;
use mscv_proto::v1;

/// Replay's Stats now.
pub async fn stats(c: &mut ReplayClient) -> v1::ReplayStats {
    c.stats(v1::ReplayStatsRequest {})
        .await
        .unwrap()
        .into_inner()
}

/// Polls replay's Stats until `cond` holds and returns them; fails after `timeout` naming
/// `what`, with the last Stats seen.
pub async fn wait_until_stats(
    c: &mut ReplayClient,
    what: &str,
    timeout: Duration,
    cond: impl Fn(&v1::ReplayStats) -> bool,
) -> v1::ReplayStats {
    crate::wait_for_async(what, timeout, async || {
        let s = stats(c).await;
        if cond(&s) { Ok(s) } else { Err(s) }
    })
    .await
}
