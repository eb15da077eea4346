//! The load generator: N synthetic actors on a shared [`Schedule`], over gRPC (one connection
//! and at most one `Insert` in flight per stream) or over shared memory (N publishers on a
//! few sender threads), each printing what it sent for the parent to check.
//!
//! A child process of its own so that its CPU is measured apart from replay's, and so that
//! both transports are driven by the same clock and the same accounting.

use std::io::Read;
use std::sync::Arc;
use std::time::{Duration, Instant};

use mscv_harness::segment_bench::{hopper_segment, percentile};
use mscv_proto::client::{self, BearerToken, ReplayClient};
use mscv_proto::v1;
use mscv_replay::shm::{ChannelConfig, SegmentPublisher};
use mscv_types::Segment;
use serde_json::json;

use crate::roles::raise_open_files;
use crate::{Args, Error};

fn bearer(args: &Args) -> Result<BearerToken, Error> {
    Ok(BearerToken::new(
        (!args.token.is_empty()).then_some(args.token.as_str()),
    )?)
}

/// The load generator's clock: stream `i` of `n` has segment slot `k` due at
/// `t0 + (k + i / n) / rate`; slots due from `warm_end` to `end` are measured.
#[derive(Debug, Clone, Copy)]
struct Schedule {
    t0: Instant,
    warm_end: Instant,
    end: Instant,
    period: f64,
}

impl Schedule {
    fn new(args: &Args) -> Schedule {
        let t0 = Instant::now();
        let warm_end = t0 + Duration::from_secs_f64(args.warmup);
        Schedule {
            t0,
            warm_end,
            end: warm_end + Duration::from_secs_f64(args.seconds),
            period: 1.0 / args.rate,
        }
    }

    fn due(&self, k: u64, phase: f64) -> Instant {
        self.t0 + Duration::from_secs_f64(self.period * (k as f64 + phase))
    }

    /// Slots of a stream with `phase` due by `t` (and before the end).
    fn slots(&self, t: Instant, phase: f64) -> u64 {
        let t = t.min(self.end);
        let x = t.duration_since(self.t0).as_secs_f64() / self.period - phase;
        if x < 0.0 {
            0
        } else {
            let k = x.floor() as u64 + 1;
            // a slot exactly at the end is not due
            if t == self.end && (x - x.floor()) < 1e-12 {
                k - 1
            } else {
                k
            }
        }
    }

    fn measured(&self, t: Instant) -> bool {
        t >= self.warm_end && t < self.end
    }

    /// Prints `start` and `stop` at the window's edges (the parent samples CPU and Stats then).
    fn announce(self) -> std::thread::JoinHandle<()> {
        std::thread::spawn(move || {
            for (at, word) in [(self.warm_end, "start"), (self.end, "stop")] {
                if let Some(wait) = at.checked_duration_since(Instant::now()) {
                    std::thread::sleep(wait);
                }
                println!("{word}");
            }
        })
    }
}

/// What one stream (or one sender thread) of the load generator did.
#[derive(Debug, Default)]
struct StreamOut {
    /// Segments sent per stream, in stream order.
    sent: Vec<(usize, u64)>,
    /// Slots not offered: a gRPC stream over its queue bound, a shared-memory send too late.
    stalled: u64,
    /// Segments sent in slots or calls that started in the measured window.
    window_sent: u64,
    /// Latencies (ns) of the calls or sends started in the measured window.
    latency_ns: Vec<u64>,
}

fn print_result(n: usize, outs: Vec<StreamOut>, error: Option<String>) {
    let mut sent = vec![0u64; n];
    let (mut stalled, mut window_sent) = (0u64, 0u64);
    let mut lat = Vec::new();
    for o in outs {
        for (i, s) in o.sent {
            sent[i] = s;
        }
        stalled += o.stalled;
        window_sent += o.window_sent;
        lat.extend(o.latency_ns);
    }
    let r = json!({
        "sent": sent,
        "stalled": stalled,
        "window_sent": window_sent,
        "ops": lat.len(),
        "p50_ns": percentile(&mut lat, 0.50),
        "p99_ns": percentile(&mut lat, 0.99),
        "max_ns": percentile(&mut lat, 1.0),
        "error": error,
    });
    println!("result {r}");
}

/// Synthetic actors over gRPC: one connection each, calls of what is due.
pub(crate) fn load_grpc_main(args: &Args) -> Result<(), Error> {
    raise_open_files();
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(args.load_threads.max(1))
        .enable_all()
        .build()?;
    let n = args.streams;
    rt.block_on(async {
        let token = bearer(args)?;
        // connect every stream first (TLS handshakes included), at most 64 at once
        let limit = Arc::new(tokio::sync::Semaphore::new(64));
        let mut connecting = tokio::task::JoinSet::new();
        for i in 0..n {
            let (addr, token, limit) = (args.addr.clone(), token.clone(), limit.clone());
            connecting.spawn(async move {
                let _permit = limit.acquire().await;
                let channel = client::connect(&addr).await?;
                Ok::<_, Error>((i, client::replay_client(channel, token)))
            });
        }
        let mut clients: Vec<Option<ReplayClient>> = vec![None; n];
        while let Some(r) = connecting.join_next().await {
            let (i, c) = r??;
            clients[i] = Some(c);
        }
        println!("ready");
        let schedule = Schedule::new(args);
        let announcer = schedule.announce();
        let mut streams = tokio::task::JoinSet::new();
        for (i, c) in clients.into_iter().enumerate() {
            let c = c.ok_or("a stream did not connect")?;
            let (batch, buffer) = (args.insert_batch.max(1) as u64, args.insert_buffer as u64);
            streams.spawn(grpc_stream(i, n, c, schedule, batch, buffer));
        }
        let mut outs = Vec::with_capacity(n);
        let mut error = None;
        while let Some(r) = streams.join_next().await {
            match r? {
                Ok(o) => outs.push(o),
                Err(e) => {
                    error.get_or_insert(e.0);
                    outs.push(e.1);
                }
            }
        }
        let _ = announcer.join();
        print_result(n, outs, error);
        Ok(())
    })
}

/// One synthetic remote actor: at each slot, one `Insert` call of what is due (up to `batch`);
/// at most one call in flight; more than `buffer` due stalls the rest. On error, the message
/// and what was sent before it.
async fn grpc_stream(
    i: usize,
    n: usize,
    mut client: ReplayClient,
    s: Schedule,
    batch: u64,
    buffer: u64,
) -> Result<StreamOut, (String, StreamOut)> {
    let template = Arc::new(hopper_segment(i as u32 + 1));
    let phase = i as f64 / n as f64;
    let mut out = StreamOut::default();
    let (mut sent, mut stalled) = (0u64, 0u64);
    loop {
        let now = Instant::now();
        if now >= s.end {
            break;
        }
        let mut due = s.slots(now, phase) - stalled;
        if due > sent + buffer {
            stalled += due - sent - buffer;
            due = sent + buffer;
        }
        if due == sent {
            let next = s.due(sent + stalled, phase);
            if next >= s.end {
                break;
            }
            tokio::time::sleep_until(next.into()).await;
            continue;
        }
        let take = (due - sent).min(batch);
        let tpl = template.clone();
        // made when the stream asks for each: the actor builds its call's messages first, which
        // costs the same CPU and more memory
        let messages = (sent..sent + take).map(move |seq| {
            let mut m = v1::Segment::from(&*tpl);
            if let Some(h) = m.header.as_mut() {
                h.seq = seq;
            }
            m
        });
        let started = Instant::now();
        let r = client.insert(tokio_stream::iter(messages)).await;
        let took = started.elapsed().as_nanos() as u64;
        let r = match r {
            Ok(r) => r.into_inner(),
            Err(e) => {
                out.sent.push((i, sent));
                out.stalled = stalled;
                return Err((format!("stream {i}: Insert failed: {e}"), out));
            }
        };
        if u64::from(r.accepted) != take {
            out.sent.push((i, sent + u64::from(r.accepted)));
            out.stalled = stalled;
            return Err((
                format!(
                    "stream {i}: replay accepted {} of {take}: {:?}",
                    r.accepted,
                    r.rejections.first().map(|j| &j.reason)
                ),
                out,
            ));
        }
        if s.measured(started) {
            out.latency_ns.push(took);
            out.window_sent += take;
        }
        sent += take;
    }
    out.sent.push((i, sent));
    out.stalled = stalled;
    Ok(out)
}

/// Synthetic co-located actors: N publishers on `--load-threads` threads.
pub(crate) fn load_shm_main(args: &Args) -> Result<(), Error> {
    let n = args.streams;
    let mut config = ChannelConfig::with_prefix(args.run.clone(), Some(args.prefix.clone()));
    // this process creates the channel, so its limit holds; replay's default is 64
    config.max_publishers = config.max_publishers.max(n);
    let publishers = (0..n)
        .map(|_| SegmentPublisher::new(&config))
        .collect::<Result<Vec<_>, _>>()?;
    println!("ready");
    for p in &publishers {
        p.wait_for_subscriber(Duration::from_secs(60))?;
    }
    let schedule = Schedule::new(args);
    let announcer = schedule.announce();
    let threads = args.load_threads.clamp(1, n.max(1));
    let results: Vec<Result<StreamOut, (String, StreamOut)>> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..threads)
            .map(|j| {
                let mine: Vec<(usize, &SegmentPublisher)> = publishers
                    .iter()
                    .enumerate()
                    .filter(|(i, _)| i % threads == j)
                    .collect();
                scope.spawn(move || shm_sender(mine, n, schedule))
            })
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|_| Err(("sender panicked".into(), StreamOut::default())))
            })
            .collect()
    });
    let _ = announcer.join();
    let mut outs = Vec::new();
    let mut error = None;
    for r in results {
        match r {
            Ok(o) => outs.push(o),
            Err((e, o)) => {
                error.get_or_insert(e);
                outs.push(o);
            }
        }
    }
    print_result(n, outs, error);
    // the publishers stay until the parent has seen replay take every segment
    let mut sink = Vec::new();
    let _ = std::io::stdin().read_to_end(&mut sink);
    drop(publishers);
    Ok(())
}

/// One sender thread: its streams' slots in time order, one `send` each.
fn shm_sender(
    mine: Vec<(usize, &SegmentPublisher)>,
    n: usize,
    s: Schedule,
) -> Result<StreamOut, (String, StreamOut)> {
    let mut segments: Vec<Segment> = mine
        .iter()
        .map(|(i, _)| hopper_segment(*i as u32 + 1))
        .collect();
    let mut seqs = vec![0u64; mine.len()];
    let mut out = StreamOut::default();
    let late = Duration::from_secs_f64(s.period);
    'slots: for k in 0u64.. {
        for (j, (i, publisher)) in mine.iter().enumerate() {
            let due = s.due(k, *i as f64 / n as f64);
            if due >= s.end {
                break 'slots;
            }
            let now = Instant::now();
            if let Some(wait) = due.checked_duration_since(now) {
                std::thread::sleep(wait);
            } else if now - due > late {
                // an actor whose send blocked this long did not step meanwhile
                out.stalled += 1;
                continue;
            }
            segments[j].header.seq = seqs[j];
            let started = Instant::now();
            if let Err(e) = publisher.send(&segments[j]) {
                out.sent = mine.iter().map(|(i, _)| *i).zip(seqs).collect();
                return Err((format!("stream {i}: send failed: {e}"), out));
            }
            if s.measured(started) {
                out.latency_ns.push(started.elapsed().as_nanos() as u64);
                out.window_sent += 1;
            }
            seqs[j] += 1;
        }
    }
    out.sent = mine.iter().map(|(i, _)| *i).zip(seqs).collect();
    Ok(out)
}
