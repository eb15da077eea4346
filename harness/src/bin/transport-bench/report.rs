//! The markdown written between the markers of `--out`: the command that reproduces the run,
//! shared memory against gRPC, and the throughput, latency and compression tables.
//!
//! Formatting only, on finished measurements, so that the wording of the report can change
//! without touching how anything is measured.

use std::fmt::Write as _;

use mscv_harness::segment_bench::{self, ACT, OBS, STEPS, segment_bytes};
use mscv_proto::client::Compression;
use mscv_types::Segment;

use crate::Args;
use crate::results::Results;

pub(crate) const BEGIN: &str = "<!-- transport-bench:begin -->";
pub(crate) const END: &str = "<!-- transport-bench:end -->";

fn command(args: &Args) -> String {
    format!(
        "cargo run{} -p mscv-harness --bin transport-bench -- --segments {} \
         --grpc-segments {} --latency-segments {} --rate {} --subscriber-buffer {} \
         --insert-batch {} --compression-segments {}",
        // the dev profile is optimized too, so the report must say which one ran
        if cfg!(debug_assertions) {
            ""
        } else {
            " --release"
        },
        args.segments,
        args.grpc_segments,
        args.latency_segments,
        args.rate,
        args.subscriber_buffer,
        args.insert_batch,
        args.compression_segments
    )
}

pub(crate) fn report(args: &Args, machine: &str, cpu: &str, r: &Results) -> String {
    let mut s = segment_bench::report_head(BEGIN, &command(args), machine, cpu);
    let _ = writeln!(
        s,
        "- segment: {STEPS} steps, obs {OBS}, act {ACT}: {} bytes (72-byte header + {} `f32`); \
         MB/s counts these bytes on both transports\n\
         - every phase runs between two processes: the actor side is this binary started again; \
         the replay side is a bare iceoryx2 subscriber in this process, or the real replay \
         service (`mscv_replay_service::run`, iceoryx2 ingest thread and gRPC server, on \
         127.0.0.1) in this process\n\
         - the load average and CPU use show how busy the machine was: on a loaded machine the \
         tails measure the scheduler more than the transport\n",
        segment_bytes(),
        Segment::payload_len_for(STEPS, OBS, ACT),
    );
    let shm_insert = &r.shm[r.shm.len() - 1].1;
    let grpc_batched = &r.grpc[0].1;
    let (best_name, grpc_best) = r
        .grpc
        .iter()
        .max_by(|a, b| a.1.segments_per_s.total_cmp(&b.1.segments_per_s))
        .map(|(n, t)| (n.as_str(), t))
        .unwrap_or((r.grpc[0].0.as_str(), grpc_batched));
    let shm_backoff = &r.shm_latency[r.shm_latency.len() - 1].1;
    let ratio = |a: f64, b: f64| format!("{:.1}x", a / b);
    let _ = writeln!(
        s,
        "### Shared memory against gRPC, same run\n\n\
         | measure | shared memory | gRPC `Insert` | shared memory / gRPC |\n|---|---:|---:|---:|\n\
         | segments/s into the replay service (gRPC: calls of {}, as actors send) | {:.0} | {:.0} | {} |",
        args.insert_batch,
        r.service_shm.segments_per_s,
        grpc_batched.segments_per_s,
        ratio(r.service_shm.segments_per_s, grpc_batched.segments_per_s),
    );
    if !std::ptr::eq(grpc_best, grpc_batched) {
        let _ = writeln!(
            s,
            "| segments/s into the replay service (gRPC: its fastest row, {best_name}) | {:.0} | {:.0} | {} |",
            r.service_shm.segments_per_s,
            grpc_best.segments_per_s,
            ratio(r.service_shm.segments_per_s, grpc_best.segments_per_s),
        );
    }
    let _ = writeln!(
        s,
        "| segments/s, shared memory into a bare `Replay` (no service) | {:.0} | {:.0} | {} |\n\
         | latency p50, us (last column: gRPC / shared memory) | {:.1} | {:.1} | {} |\n\
         | latency p99, us (last column: gRPC / shared memory) | {:.1} | {:.1} | {} |\n\n\
         Latency compares the backoff receiver (one way, what the replay service uses) with a \
         one-segment `Insert` call (round trip: sent, decoded, stored, answered).\n",
        shm_insert.segments_per_s,
        grpc_batched.segments_per_s,
        ratio(shm_insert.segments_per_s, grpc_batched.segments_per_s),
        shm_backoff.p50_us,
        r.grpc_latency.p50_us,
        ratio(r.grpc_latency.p50_us, shm_backoff.p50_us),
        shm_backoff.p99_us,
        r.grpc_latency.p99_us,
        ratio(r.grpc_latency.p99_us, shm_backoff.p99_us),
    );
    let _ = writeln!(
        s,
        "### Throughput, senders back to back\n\n\
         | transport | receiver | segments | segments/s | MB/s | sender |\n\
         |---|---|---:|---:|---:|---|"
    );
    for (name, t) in &r.shm {
        let _ = writeln!(
            s,
            "| iceoryx2 | {name} | {} | {:.0} | {:.0} | {} |",
            args.segments, t.segments_per_s, t.mb_per_s, t.sender
        );
    }
    let _ = writeln!(
        s,
        "| iceoryx2 | replay service (ingest thread; until `Stats` counts all) | {} | {:.0} | {:.0} | {} |",
        args.grpc_segments,
        r.service_shm.segments_per_s,
        r.service_shm.mb_per_s,
        r.service_shm.sender
    );
    for (name, t) in &r.grpc {
        let n = if name.starts_with("1 segment") {
            (args.grpc_segments / 5).max(1)
        } else {
            args.grpc_segments
        };
        let _ = writeln!(
            s,
            "| gRPC `Insert` | replay service, {name} | {n} | {:.0} | {:.0} | {} |",
            t.segments_per_s, t.mb_per_s, t.sender
        );
    }
    let _ = writeln!(
        s,
        "\n### Latency ({} segments paced at {} Hz)\n\n\
         | transport | receiver | what is timed | p50 (us) | p99 (us) | max (us) | sender |\n\
         |---|---|---|---:|---:|---:|---|",
        args.latency_segments, args.rate
    );
    for (name, l) in &r.shm_latency {
        let _ = writeln!(
            s,
            "| iceoryx2 | {name} | before `send` to the decoded `Segment` | {:.1} | {:.1} | {:.1} | {} |",
            l.p50_us, l.p99_us, l.max_us, l.sender
        );
    }
    let l = &r.grpc_latency;
    let _ = writeln!(
        s,
        "| gRPC `Insert` | replay service | one-segment call, round trip | {:.1} | {:.1} | {:.1} | {} |",
        l.p50_us, l.p99_us, l.max_us, l.sender
    );
    if let Some((plain, _)) = r.compression.first() {
        let _ = writeln!(
            s,
            "\n### Compression of `Insert` (real Hopper segments)\n\n\
             {} segments per row in calls of {}, Hopper stepped by a Gaussian policy. Bytes and \
             CPU times are per segment's protobuf message at tonic's levels (gzip 6, zstd 3), \
             measured in this process; segments/s is `Insert` into the replay service on \
             loopback with the actor's `insert_compression`. Break-even link: below this \
             speed, the transmission time a segment saves exceeds what compressing and \
             decompressing it costs, so a sender held back by the link gains from it.\n\n\
             | compression | bytes per segment | of plain | compress (us) | decompress (us) | \
             segments/s into the service | break-even link (Mbit/s) |\n\
             |---|---:|---:|---:|---:|---:|---:|",
            args.compression_segments, args.insert_batch
        );
        for (c, t) in &r.compression {
            let saved_bits = (plain.bytes - c.bytes) * 8.0;
            let cost_s = (c.compress_us + c.decompress_us) / 1e6;
            let even = if c.name == Compression::None || cost_s <= 0.0 {
                "-".to_string()
            } else {
                format!("{:.0}", saved_bits / cost_s / 1e6)
            };
            let _ = writeln!(
                s,
                "| {} | {:.0} | {:.1} % | {:.1} | {:.1} | {:.0} | {even} |",
                c.name,
                c.bytes,
                100.0 * c.bytes / plain.bytes,
                c.compress_us,
                c.decompress_us,
                t.segments_per_s
            );
        }
    }
    let _ = write!(s, "{END}");
    s
}

pub(crate) const TEMPLATE: &str = "# Segment transport benchmark\n\n\
How fast trajectory segments move from an actor to replay. Sizes are Hopper's: 1000-step \
segments, obs 11, act 3.\n\n\
<!-- transport-bench:begin -->\n<!-- transport-bench:end -->\n";
