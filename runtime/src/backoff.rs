//! Exponential backoff with jitter, for reconnecting to a peer that is not up (yet) and for
//! retrying deliveries; how to say why an attempt failed.

use std::time::Duration;

use rand::Rng;
use serde::{Deserialize, Serialize};
use tokio_util::sync::CancellationToken;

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

    /// Sleeps the next delay; `false` if `stop` was cancelled first.
    pub async fn wait(&mut self, stop: &CancellationToken) -> bool {
        let d = self.next_delay();
        tokio::select! {
            () = tokio::time::sleep(d) => true,
            () = stop.cancelled() => false,
        }
    }
}

/// An error and its sources, `a: b: c`, and a hint where they look like one end dialing TLS and
/// the other not ([`tls_mismatch_hint`]). tonic's transport errors say what went wrong (refused,
/// reset, timed out) only in their sources.
pub fn error_chain(e: &(dyn std::error::Error + 'static)) -> String {
    with_hint(chain(e))
}

fn chain(e: &(dyn std::error::Error + 'static)) -> String {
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

/// A status's message and the sources behind it, with [`error_chain`]'s hint.
pub fn status_chain(status: &tonic::Status) -> String {
    with_hint(match std::error::Error::source(status) {
        Some(s) => format!("{}: {}", status.message(), chain(s)),
        None => status.message().to_string(),
    })
}

fn with_hint(text: String) -> String {
    match tls_mismatch_hint(&text, crate::tls::client_enabled()) {
        Some(hint) => format!("{text} ({hint})"),
        None => text,
    }
}

/// What to do about an error that looks like TLS on one end only, from the error's text and
/// whether this client dials TLS (`MSCV_TLS_CA` set). Neither side says so itself: a TLS client
/// of a plaintext server gets rustls's "corrupt message of type InvalidContentType", and a
/// plaintext client of a TLS server gets h2's "frame with invalid size", a broken pipe, or,
/// when the server's TLS alert loses the race with its close (seen on a loaded machine),
/// "connection closed".
pub fn tls_mismatch_hint(error: &str, client_tls: bool) -> Option<&'static str> {
    if client_tls {
        if error.contains("InvalidContentType") {
            return Some(
                "this client dials TLS (MSCV_TLS_CA is set) and the server answered in \
                 plaintext: serve TLS there (MSCV_TLS_CERT, MSCV_TLS_KEY) or unset MSCV_TLS_CA",
            );
        }
        if error.contains("invalid peer certificate") {
            return Some(
                "the server's certificate is not one MSCV_TLS_CA vouches for under the name \
                 dialed: check MSCV_TLS_CA, and MSCV_TLS_DOMAIN when the certificate is for \
                 another name than the address",
            );
        }
    } else if [
        "frame with invalid size",
        "broken pipe",
        "connection closed",
    ]
    .iter()
    .any(|symptom| error.contains(symptom))
    {
        return Some(
            "if the server serves TLS, this plaintext client cannot talk to it: set MSCV_TLS_CA \
             to the certificate of the CA that signed the server's",
        );
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tls_on_one_end_only_gets_a_hint_and_other_errors_none() {
        let tls_to_plain = "transport error: received corrupt message of type InvalidContentType";
        assert!(tls_mismatch_hint(tls_to_plain, true).is_some_and(|h| h.contains("plaintext")));
        assert!(tls_mismatch_hint(tls_to_plain, false).is_none());
        let plain_to_tls = "h2 protocol error: connection error detected: frame with invalid size";
        assert!(tls_mismatch_hint(plain_to_tls, false).is_some_and(|h| h.contains("MSCV_TLS_CA")));
        assert!(tls_mismatch_hint(plain_to_tls, true).is_none());
        let closed = "transport error: operation was canceled: connection closed";
        assert!(tls_mismatch_hint(closed, false).is_some_and(|h| h.contains("MSCV_TLS_CA")));
        assert!(tls_mismatch_hint(closed, true).is_none());
        let other_ca = "transport error: invalid peer certificate: BadSignature";
        assert!(tls_mismatch_hint(other_ca, true).is_some_and(|h| h.contains("MSCV_TLS_DOMAIN")));
        for other in [
            "tcp connect error: Connection refused (os error 111)",
            "stream ended",
        ] {
            assert_eq!(tls_mismatch_hint(other, true), None);
            assert_eq!(tls_mismatch_hint(other, false), None);
        }
    }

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
