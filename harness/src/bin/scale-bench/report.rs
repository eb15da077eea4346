//! The markdown written between the markers of `--out`: the command that reproduces the run,
//! the tables of both phases and where each transport saturates.
//!
//! Formatting only, on finished measurements, so that the wording of the report can change
//! without touching how anything is measured.

use std::fmt::Write as _;

use mscv_harness::segment_bench::{self, ACT, OBS, STEPS, segment_bytes};

use crate::actors::ActorRun;
use crate::points::Point;
use crate::{Args, Transport};

pub(crate) const BEGIN: &str = "<!-- scale-bench:begin -->";
pub(crate) const END: &str = "<!-- scale-bench:end -->";

/// A point saturates when replay accepts less than this share of the offered segments.
const SATURATED_SHARE: f64 = 0.95;
/// ... or when its latency p99 is this many times the p99 of the transport's smallest N.
const P99_JUMP: f64 = 10.0;

fn command(a: &Args) -> String {
    let list = |v: &[usize]| v.iter().map(usize::to_string).collect::<Vec<_>>().join(",");
    let transports = a
        .transports
        .iter()
        .map(|t| t.flag())
        .collect::<Vec<_>>()
        .join(",");
    format!(
        "cargo run{} -p mscv-harness --bin scale-bench -- --n {} --rate {} --seconds {} \
         --warmup {} --transports {transports} --shm-max {} --insert-batch {} --insert-buffer {} \
         --load-threads {} --actors {} --actor-seconds {} --actor-threads {} --actor-envs {} \
         --actor-segment-len {}",
        // the dev profile is optimized too, so the report must say which one ran
        if cfg!(debug_assertions) {
            ""
        } else {
            " --release"
        },
        list(&a.n),
        a.rate,
        a.seconds,
        a.warmup,
        a.shm_max,
        a.insert_batch,
        a.insert_buffer,
        a.load_threads,
        a.actors,
        a.actor_seconds,
        a.actor_threads,
        a.actor_envs,
        a.actor_segment_len,
    )
}

/// The smallest N of `transport` that bends: (N, why).
fn saturation(points: &[Point], transport: Transport) -> Option<(usize, String)> {
    let mine: Vec<&Point> = points.iter().filter(|p| p.transport == transport).collect();
    let base_p99 = mine.first()?.p99_ms;
    for p in &mine {
        if p.accepted < SATURATED_SHARE * p.offered {
            return Some((
                p.n,
                format!(
                    "accepted {:.0} of {:.0} offered segments/s ({:.0} %)",
                    p.accepted,
                    p.offered,
                    100.0 * p.accepted / p.offered
                ),
            ));
        }
        if base_p99 > 0.0 && p.p99_ms > P99_JUMP * base_p99 {
            return Some((
                p.n,
                format!(
                    "latency p99 {:.1} ms, {:.0}x the {:.2} ms at N = {}",
                    p.p99_ms,
                    p.p99_ms / base_p99,
                    base_p99,
                    mine[0].n
                ),
            ));
        }
    }
    None
}

pub(crate) fn report(
    a: &Args,
    machine: &str,
    cpu: &str,
    idle: f64,
    points: &[Point],
    skipped: &[String],
    actors: &[ActorRun],
) -> String {
    let mut s = segment_bench::report_head(BEGIN, &command(a), machine, cpu);
    let _ = writeln!(
        s,
        "- load: N synthetic actors, each {} segments/s of {STEPS}-step Hopper segments (obs {OBS}, \
         act {ACT}: {} bytes, {:.0} KB/s per actor), distinct actor ids, consecutive sequence \
         numbers; {} s of load, then {} s measured per point\n\
         - each point: a fresh replay service in its own process (`mscv_replay_service::run` on \
         127.0.0.1, no learner) and the load generator in another; replay CPU from \
         /proc/<pid>/stat over the measured seconds\n\
         - gRPC: one connection per actor, `Insert` calls of what is due (at most {}, the \
         actor's `insert_batch`; queue bound {}), bearer token {}; TLS: a throwaway CA \
         (`scripts/make-test-ca.sh`), rustls on both ends\n\
         - shared memory: N iceoryx2 publishers in the load generator on {} threads, the \
         channel's `max_publishers` raised to N; N above {} not run\n\
         - latency: gRPC per call (round trip: sent, decoded, stored, answered); shared memory \
         per `send` (copy into shared memory, waiting for room when replay lags)\n\
         - replay with nothing to take in used {idle:.3} cores (its ingest thread polls the \
         channel); \"above idle\" subtracts that\n",
        a.rate,
        segment_bytes(),
        a.rate * segment_bytes() as f64 / 1e3,
        a.warmup,
        a.seconds,
        a.insert_batch,
        a.insert_buffer,
        if a.token.is_empty() { "off" } else { "on" },
        a.load_threads,
        a.shm_max,
    );
    let _ = writeln!(
        s,
        "### Synthetic actors into one replay service\n\n\
         | transport | N | offered seg/s | sent seg/s | accepted seg/s | accepted / offered | \
         replay CPU (cores) | replay CPU per segment (us) | the same above idle (us) | load \
         generator CPU (cores) | latency p50 / p99 / max (ms) | MB/s accepted | all sent \
         accepted once |\n\
         |---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|---:|---|"
    );
    for p in points {
        let check = match &p.check {
            Ok(n) => format!("yes ({n})"),
            Err(e) => format!("**no**: {e}"),
        };
        let stalled = if p.stalled > 0 {
            format!(" ({} slots stalled)", p.stalled)
        } else {
            String::new()
        };
        let _ = writeln!(
            s,
            "| {} | {} | {:.0} | {:.0}{stalled} | {:.0} | {:.2} | {:.2} | {:.0} | {:.0} | {:.2} | {:.2} / {:.2} / {:.1} | {:.0} | {check} |",
            p.transport.name(),
            p.n,
            p.offered,
            p.sent,
            p.accepted,
            p.accepted / p.offered,
            p.replay_cores,
            p.replay_us_per_segment,
            (p.replay_cores - idle).max(0.0) * 1e6 / p.accepted.max(1e-9),
            p.load_cores,
            p.p50_ms,
            p.p99_ms,
            p.max_ms,
            p.accepted * segment_bytes() as f64 / 1e6,
        );
    }
    for k in skipped {
        let _ = writeln!(s, "\n{k}");
    }
    let _ = writeln!(
        s,
        "\n### Saturation\n\nThe smallest N where replay accepted less than {:.0} % of the \
         offered segments/s or the latency p99 reached {P99_JUMP:.0}x that of the smallest N:\n",
        100.0 * SATURATED_SHARE
    );
    for t in &a.transports {
        if !points.iter().any(|p| p.transport == *t) {
            continue;
        }
        let line = match saturation(points, *t) {
            Some((n, why)) => {
                let p = points.iter().find(|p| p.transport == *t && p.n == n);
                let cpu = p.map_or(0.0, |p| p.replay_cores + p.load_cores);
                format!(
                    "N = {n} ({n} x {} = {:.0} segments/s offered): {why}; replay and load \
                     generator used {cpu:.2} of the {} cores",
                    a.rate,
                    n as f64 * a.rate,
                    std::thread::available_parallelism().map_or(0, |c| c.get())
                )
            }
            None => {
                let top = points
                    .iter()
                    .filter(|p| p.transport == *t)
                    .map(|p| p.n)
                    .max()
                    .unwrap_or(0);
                format!("none up to N = {top}")
            }
        };
        let _ = writeln!(s, "- {}: {line}", t.name());
    }
    if !actors.is_empty() {
        let _ = writeln!(
            s,
            "\n### Real actors, shared memory against gRPC with TLS\n\n\
             {} `actor` processes each ({} thread, {} environments, segments of at most {} steps; \
             Hopper's episodes under the initial policy are far shorter, and an episode end \
             closes a segment), acting with an initial policy from a minimal `PolicyService`, \
             into a fresh replay service; measured for {} s once every actor had delivered; \
             then SIGTERM, each actor delivers what it holds, and replay's per-actor counts \
             (Stats `actors`) are compared with what each actor says it delivered.\n\n\
             | transport | segments/s | steps/s | replay CPU (cores) | replay CPU per segment (us) | \
             actors' CPU (cores) | steps per actor CPU-second | per actor: accepted / delivered \
             segments, steps | none lost or duplicated |\n\
             |---|---:|---:|---:|---:|---:|---:|---|---|",
            a.actors, a.actor_threads, a.actor_envs, a.actor_segment_len, a.actor_seconds
        );
        for r in actors {
            let per: Vec<String> = r
                .actors
                .iter()
                .map(|(id, seg, ds, st, dt)| format!("{id}: {seg} / {ds}, {st} / {dt}"))
                .collect();
            let check = match &r.check {
                Ok(n) => format!("yes ({n} segments)"),
                Err(e) => format!("**no**: {e}"),
            };
            let warn = if r.warnings > 0 {
                format!("; {} warnings in the actors' logs", r.warnings)
            } else {
                String::new()
            };
            let _ = writeln!(
                s,
                "| {} | {:.0} | {:.0} | {:.2} | {:.0} | {:.2} | {:.0} | {} | {check}{warn} |",
                r.transport.name(),
                r.segments_per_s,
                r.steps_per_s,
                r.replay_cores,
                r.replay_us_per_segment,
                r.actor_cores,
                r.steps_per_s / r.actor_cores.max(1e-9),
                per.join("; "),
            );
        }
        let shm = actors.iter().find(|r| r.transport == Transport::Shm);
        let tls = actors.iter().find(|r| r.transport == Transport::GrpcTls);
        if let (Some(shm), Some(tls)) = (shm, tls) {
            let ratio = tls.segments_per_s / shm.segments_per_s;
            let clean = shm.check.is_ok() && tls.check.is_ok();
            let _ = writeln!(
                s,
                "\ngRPC with TLS / shared memory, same actor count, same run: **{ratio:.2}x** \
                 segments/s ({:.2}x steps/s); goal >= 0.8x with none lost or duplicated: **{}**.",
                tls.steps_per_s / shm.steps_per_s,
                if ratio >= 0.8 && clean {
                    "met"
                } else {
                    "not met"
                }
            );
        }
    }
    let _ = write!(s, "{END}");
    s
}

pub(crate) const TEMPLATE: &str = "# Scale benchmark\n\n\
How many actors one replay service takes in.\n\n\
<!-- scale-bench:begin -->\n<!-- scale-bench:end -->\n";
