//! Exponential backoff with jitter, for reconnecting to a peer that is not up (yet) and for
//! retrying deliveries; how to say why an attempt failed.

use std::time::Duration;

use rand::Rng;
use serde::{Deserialize, Serialize};

/// The delays between attempts: `initial_ms`, doubling up to `max_ms`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BackoffConfig {
    pub initial_ms: u64,
    pub max_ms: u64,
}

impl Default for BackoffConfig {
    fn default() -> Self {
        BackoffConfig {
            initial_ms: 100,
            max_ms: 5000,
        }
    }
}

impl BackoffConfig {
    pub fn validate(&self) -> Result<(), String> {
        if self.initial_ms == 0 || self.max_ms < self.initial_ms {
            return Err(format!(
                "needs 0 < initial_ms <= max_ms, got {} and {}",
                self.initial_ms, self.max_ms
            ));
        }
        Ok(())
    }
}

/// Counts failed attempts and says how long to wait before the next one.
#[derive(Debug, Clone)]
pub struct Backoff {
    config: BackoffConfig,
    attempt: u32,
}

impl Backoff {
    pub fn new(config: BackoffConfig) -> Self {
        Backoff { config, attempt: 0 }
    }

    /// Failed attempts since the last success.
    pub fn attempt(&self) -> u32 {
        self.attempt
    }

    /// The wait after one more failure: the doubled delay, capped, then drawn uniformly from
    /// its upper half ("equal jitter"), so that many clients restarted together spread out
    /// while none retries much sooner than the schedule says.
    pub fn next_delay(&mut self) -> Duration {
        let shift = self.attempt.min(20);
        self.attempt = self.attempt.saturating_add(1);
        let base = self
            .config
            .initial_ms
            .saturating_mul(1 << shift)
            .min(self.config.max_ms);
        let half = base / 2;
        Duration::from_millis(half + rand::rng().random_range(0..=base - half))
    }

    /// The peer answered: the next failure starts the schedule over.
    pub fn reset(&mut self) {
        self.attempt = 0;
    }

    /// Sleeps the next delay; `false` if `stop` turned true first.
    pub async fn wait(&mut self, stop: &mut tokio::sync::watch::Receiver<bool>) -> bool {
        let d = self.next_delay();
        tokio::select! {
            () = tokio::time::sleep(d) => true,
            _ = stop.wait_for(|s| *s) => false,
        }
    }
}

/// An error and its sources, `a: b: c`. tonic's transport errors say what went wrong (refused,
/// reset, timed out) only in their sources.
pub fn error_chain(e: &(dyn std::error::Error + 'static)) -> String {
    let mut out = e.to_string();
    let mut source = e.source();
    while let Some(s) = source {
        let text = s.to_string();
        if !out.ends_with(&text) {
            out.push_str(": ");
            out.push_str(&text);
        }
        source = s.source();
    }
    out
}

/// A status's message and the sources behind it.
pub fn status_chain(status: &tonic::Status) -> String {
    match std::error::Error::source(status) {
        Some(s) => format!("{}: {}", status.message(), error_chain(s)),
        None => status.message().to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn delays_double_up_to_the_cap_and_stay_in_the_upper_half() {
        let mut b = Backoff::new(BackoffConfig {
            initial_ms: 100,
            max_ms: 1000,
        });
        for base in [100u64, 200, 400, 800, 1000, 1000] {
            let d = b.next_delay().as_millis() as u64;
            assert!((base / 2..=base).contains(&d), "{d} for {base}");
        }
        b.reset();
        assert!(b.next_delay() <= Duration::from_millis(100));
        assert!(
            BackoffConfig {
                initial_ms: 10,
                max_ms: 5
            }
            .validate()
            .is_err()
        );
    }
}
