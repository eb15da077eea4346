//! The workspace's shared test kit: polling a condition until it holds, failing the test with
//! what was awaited (and, where the condition reports it, what was last seen) once a timeout
//! has passed.
//!
//! One sync and one async form of each:
//!
//! - [`wait_until`] / [`wait_until_async`]: until `f` returns `true`;
//! - [`wait_for`] / [`wait_for_async`]: until `f` returns `Ok(value)`, handing the value back;
//!   `Err(last)` means "not yet", and the last one seen is in the failure message.
//!
//! Domain-specific waits (a stat of replay, a learner's iteration) are thin wrappers over these
//! in the tests that need them.
//!
//! With the `grpc` feature, `learner::RunningLearner` is a stand-in learner on the wire and
//! `replay` reads a replay service's Stats; with `logs`, `logs::init_logs` shows the code under
//! test's log lines in the test's output.
//!
//! `f` is checked first, then at growing intervals (10 ms doubling to 100 ms), so a condition
//! that already holds costs no sleep, and a slow one is not polled in a busy loop.

use std::fmt::Debug;
use std::time::{Duration, Instant};

#[cfg(feature = "grpc")]
pub mod learner;
#[cfg(feature = "logs")]
pub mod logs;
#[cfg(feature = "grpc")]
pub mod replay;

/// The first pause between checks.
const FIRST_PAUSE: Duration = Duration::from_millis(10);
/// The longest pause between checks.
const MAX_PAUSE: Duration = Duration::from_millis(100);

/// The pauses between checks: [`FIRST_PAUSE`], doubling up to [`MAX_PAUSE`].
struct Pauses(Duration);

impl Pauses {
    fn new() -> Self {
        Pauses(FIRST_PAUSE)
    }

    fn next(&mut self) -> Duration {
        let p = self.0;
        self.0 = (p * 2).min(MAX_PAUSE);
        p
    }
}

#[track_caller]
fn timed_out(what: &str, timeout: Duration, last: Option<&dyn Debug>) -> ! {
    match last {
        Some(last) => panic!("timed out after {timeout:?} waiting for {what}; last seen: {last:?}"),
        None => panic!("timed out after {timeout:?} waiting for {what}"),
    }
}

/// Polls `f` until it returns `true`; panics naming `what` once `timeout` has passed.
#[track_caller]
pub fn wait_until(what: &str, timeout: Duration, mut f: impl FnMut() -> bool) {
    let start = Instant::now();
    let mut pauses = Pauses::new();
    while !f() {
        if start.elapsed() >= timeout {
            timed_out(what, timeout, None);
        }
        std::thread::sleep(pauses.next());
    }
}

/// Polls `f` until it returns `Ok(value)` and returns the value; `Err(last)` is "not yet", and
/// the last such one is in the panic that names `what` once `timeout` has passed.
#[track_caller]
pub fn wait_for<T, L: Debug>(
    what: &str,
    timeout: Duration,
    mut f: impl FnMut() -> Result<T, L>,
) -> T {
    let start = Instant::now();
    let mut pauses = Pauses::new();
    loop {
        match f() {
            Ok(v) => return v,
            Err(last) if start.elapsed() >= timeout => timed_out(what, timeout, Some(&last)),
            Err(_) => std::thread::sleep(pauses.next()),
        }
    }
}

/// [`wait_until`] for an async condition, sleeping on tokio's timer between checks.
pub async fn wait_until_async(what: &str, timeout: Duration, mut f: impl AsyncFnMut() -> bool) {
    let start = Instant::now();
    let mut pauses = Pauses::new();
    while !f().await {
        if start.elapsed() >= timeout {
            timed_out(what, timeout, None);
        }
        tokio::time::sleep(pauses.next()).await;
    }
}

/// [`wait_for`] for an async condition, sleeping on tokio's timer between checks.
pub async fn wait_for_async<T, L: Debug>(
    what: &str,
    timeout: Duration,
    mut f: impl AsyncFnMut() -> Result<T, L>,
) -> T {
    let start = Instant::now();
    let mut pauses = Pauses::new();
    loop {
        match f().await {
            Ok(v) => return v,
            Err(last) if start.elapsed() >= timeout => timed_out(what, timeout, Some(&last)),
            Err(_) => tokio::time::sleep(pauses.next()).await,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_condition_that_holds_returns_at_once() {
        let start = Instant::now();
        wait_until("nothing", Duration::ZERO, || true);
        assert_eq!(wait_for("a value", Duration::ZERO, || Ok::<_, ()>(7)), 7);
        assert!(start.elapsed() < Duration::from_millis(5));
    }

    #[test]
    fn polls_until_the_condition_holds() {
        let mut n = 0;
        wait_until("the third check", Duration::from_secs(10), || {
            n += 1;
            n == 3
        });
        assert_eq!(n, 3);
        let mut n = 0;
        let got = wait_for("the third check", Duration::from_secs(10), || {
            n += 1;
            if n == 3 { Ok(n * 10) } else { Err(n) }
        });
        assert_eq!(got, 30);
    }

    #[test]
    fn a_timeout_names_what_was_awaited_and_the_last_value_seen() {
        let e = std::panic::catch_unwind(|| {
            wait_for("the answer", Duration::from_millis(30), || Err::<(), _>(41))
        })
        .unwrap_err();
        let said = e.downcast_ref::<String>().unwrap();
        assert!(said.contains("waiting for the answer"), "{said}");
        assert!(said.contains("last seen: 41"), "{said}");
        let e =
            std::panic::catch_unwind(|| wait_until("never", Duration::from_millis(30), || false))
                .unwrap_err();
        let said = e.downcast_ref::<String>().unwrap();
        assert!(
            said.contains("timed out after 30ms waiting for never"),
            "{said}"
        );
    }

    #[tokio::test]
    async fn the_async_forms_poll_and_time_out_alike() {
        let mut n = 0u32;
        // the condition borrows state across its await
        let counter = &mut n;
        wait_until_async("the third check", Duration::from_secs(10), async || {
            tokio::task::yield_now().await;
            *counter += 1;
            *counter == 3
        })
        .await;
        assert_eq!(n, 3);
        let got = wait_for_async("a value", Duration::from_secs(10), async || Ok::<_, ()>(5)).await;
        assert_eq!(got, 5);
        let e = tokio::spawn(async {
            wait_for_async("the answer", Duration::from_millis(30), async || {
                Err::<(), _>(41)
            })
            .await
        })
        .await
        .unwrap_err();
        let said = e.into_panic();
        let said = said.downcast_ref::<String>().unwrap();
        assert!(
            said.contains("waiting for the answer; last seen: 41"),
            "{said}"
        );
    }
}
