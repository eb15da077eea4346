//! What the phases measured, in the form the report reads: throughput, latency, and the
//! whole run's results.
//!
//! Plain data between the phases that fill it and the report that prints it.

use mscv_harness::segment_bench::segment_bytes;

use crate::codec::Codec;

pub(crate) struct Throughput {
    pub(crate) segments_per_s: f64,
    pub(crate) mb_per_s: f64,
    pub(crate) sender: String,
}

impl Throughput {
    pub(crate) fn new(segments: usize, seconds: f64, sender: String) -> Self {
        let segments_per_s = segments as f64 / seconds;
        Throughput {
            segments_per_s,
            mb_per_s: segments_per_s * segment_bytes() as f64 / 1e6,
            sender,
        }
    }
}

pub(crate) struct Latency {
    pub(crate) p50_us: f64,
    pub(crate) p99_us: f64,
    pub(crate) max_us: f64,
    pub(crate) sender: String,
}

pub(crate) struct Results {
    pub(crate) shm: Vec<(&'static str, Throughput)>,
    pub(crate) service_shm: Throughput,
    pub(crate) grpc: Vec<(String, Throughput)>,
    pub(crate) shm_latency: Vec<(&'static str, Latency)>,
    pub(crate) grpc_latency: Latency,
    /// Per codec: its sizes and costs, and `Insert` into the service with it.
    pub(crate) compression: Vec<(Codec, Throughput)>,
}
