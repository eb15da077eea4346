//! How many sampling calls may be in flight, in all and from one client address: each holds
//! its answer (up to `sampling.max_answer_bytes`) until it is sent, so their number bounds the
//! memory a few parallel clients can pin, and every draw waits its turn for the table's lock.

use std::collections::HashMap;
use std::net::IpAddr;
use std::sync::{Arc, Mutex};

use tonic::Status;

use crate::config::SamplingLimits;

#[derive(Debug)]
pub(crate) struct SamplingGate {
    limits: SamplingLimits,
    in_flight: Mutex<InFlight>,
}

#[derive(Debug, Default)]
struct InFlight {
    total: usize,
    /// Clients without an address (an in-process transport) share the `None` entry.
    by_client: HashMap<Option<IpAddr>, usize>,
}

/// A call's place; given back when dropped, however the call ends.
#[derive(Debug)]
pub(crate) struct Admitted {
    gate: Arc<SamplingGate>,
    client: Option<IpAddr>,
}

impl SamplingGate {
    pub fn new(limits: SamplingLimits) -> Arc<Self> {
        Arc::new(SamplingGate {
            limits,
            in_flight: Mutex::new(InFlight::default()),
        })
    }

    pub fn limits(&self) -> SamplingLimits {
        self.limits
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, InFlight> {
        self.in_flight.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// A place for one call from `client`, or RESOURCE_EXHAUSTED saying which limit is full.
    pub fn admit(self: &Arc<Self>, client: Option<IpAddr>) -> Result<Admitted, Status> {
        let mut f = self.lock();
        let mine = f.by_client.get(&client).copied().unwrap_or(0);
        let refusal = if mine >= self.limits.max_calls_per_client {
            Some(format!(
                "{mine} sampling calls from {} are in flight, the most one client may have \
                 (replay's sampling.max_calls_per_client); retry when one returns",
                client.map_or_else(|| "this client".to_string(), |ip| ip.to_string())
            ))
        } else if f.total >= self.limits.max_calls {
            Some(format!(
                "{} sampling calls are in flight, replay's limit (sampling.max_calls); retry \
                 with backoff",
                f.total
            ))
        } else {
            None
        };
        if let Some(why) = refusal {
            drop(f);
            metrics::counter!("mscv_replay_sampling_refused_total", "reason" => "in_flight")
                .increment(1);
            return Err(Status::resource_exhausted(why));
        }
        f.total += 1;
        *f.by_client.entry(client).or_insert(0) += 1;
        Ok(Admitted {
            gate: self.clone(),
            client,
        })
    }
}

impl Drop for Admitted {
    fn drop(&mut self) {
        let mut f = self.gate.lock();
        f.total = f.total.saturating_sub(1);
        if let Some(n) = f.by_client.get_mut(&self.client) {
            *n = n.saturating_sub(1);
            if *n == 0 {
                f.by_client.remove(&self.client);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn calls_are_bounded_per_client_and_in_all_and_places_come_back() {
        let gate = SamplingGate::new(SamplingLimits {
            max_answer_bytes: 1,
            max_calls: 3,
            max_calls_per_client: 2,
        });
        let a: IpAddr = "10.0.0.1".parse().unwrap();
        let b: IpAddr = "10.0.0.2".parse().unwrap();
        let a1 = gate.admit(Some(a)).unwrap();
        let _a2 = gate.admit(Some(a)).unwrap();
        let e = gate.admit(Some(a)).unwrap_err();
        assert_eq!(e.code(), tonic::Code::ResourceExhausted);
        assert!(
            e.message().contains("max_calls_per_client"),
            "{}",
            e.message()
        );
        let _b1 = gate.admit(Some(b)).unwrap();
        let e = gate.admit(Some(b)).unwrap_err();
        assert!(
            e.message().contains("sampling.max_calls)"),
            "{}",
            e.message()
        );
        drop(a1);
        gate.admit(Some(b)).unwrap();
    }
}
