//! Prometheus metrics: every process records through the `metrics` facade, and serves the
//! text exposition on `GET /metrics` where its `--metrics-listen HOST:PORT` says (off when not
//! given; port 0 picks a free one, logged).
//!
//! Names are `mscv_<process>_<what>`, with the unit as suffix (`_seconds`, `_total` for
//! counters). Durations are histograms with [`SECONDS_BUCKETS`], so that a tail can be read
//! off them (e.g. `histogram_quantile(0.99, rate(mscv_policy_act_seconds_bucket[1m]))`).

use std::net::SocketAddr;
use std::time::Duration;

use metrics_exporter_prometheus::{Matcher, PrometheusBuilder, PrometheusHandle};
use tracing::info;

use crate::Error;

/// Histogram buckets for every metric whose name ends in `_seconds`: 50 us to 60 s.
pub const SECONDS_BUCKETS: &[f64] = &[
    5e-5, 1e-4, 2.5e-4, 5e-4, 1e-3, 2.5e-3, 5e-3, 1e-2, 2.5e-2, 5e-2, 0.1, 0.25, 0.5, 1.0, 2.5,
    5.0, 10.0, 30.0, 60.0,
];

/// The `--metrics-listen` flag of every binary, for `#[command(flatten)]`.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct MetricsArgs {
    /// Serve Prometheus metrics on GET http://HOST:PORT/metrics (off when not given; port 0
    /// picks a free one and logs it). Read-only, unauthenticated: bind it where only your
    /// scraper reaches.
    #[arg(long, value_name = "HOST:PORT")]
    pub metrics_listen: Option<SocketAddr>,
}

impl MetricsArgs {
    /// Installs the recorder and serves it, if the flag was given: the bound address. Call
    /// once, inside the tokio runtime, before the process records anything.
    pub async fn serve(&self) -> Result<Option<SocketAddr>, Error> {
        match self.metrics_listen {
            Some(addr) => serve(addr).await.map(Some),
            None => Ok(None),
        }
    }
}

/// Installs the global Prometheus recorder and serves `GET /metrics` on `addr` for the life of
/// the process; the bound address.
pub async fn serve(addr: SocketAddr) -> Result<SocketAddr, Error> {
    let handle = install()?;
    let listener = tokio::net::TcpListener::bind(addr)
        .await
        .map_err(|source| Error::Bind { addr, source })?;
    let bound = listener
        .local_addr()
        .map_err(|source| Error::Bind { addr, source })?;
    let render = handle.clone();
    let app = axum::Router::new().route(
        "/metrics",
        axum::routing::get(move || {
            let h = render.clone();
            async move {
                (
                    [(
                        axum::http::header::CONTENT_TYPE,
                        "text/plain; version=0.0.4; charset=utf-8",
                    )],
                    h.render(),
                )
            }
        }),
    );
    tokio::spawn(async move {
        if let Err(e) = axum::serve(listener, app).await {
            tracing::warn!(error = %e, "the metrics endpoint stopped");
        }
    });
    // histograms drain into their buckets on upkeep; without it they grow without bound
    tokio::spawn(async move {
        let mut tick = tokio::time::interval(Duration::from_secs(5));
        loop {
            tick.tick().await;
            handle.run_upkeep();
        }
    });
    info!(metrics = %format!("http://{bound}/metrics"), "serving Prometheus metrics");
    Ok(bound)
}

fn install() -> Result<PrometheusHandle, Error> {
    let bad = |e: metrics_exporter_prometheus::BuildError| Error::BadSetting {
        name: "metrics",
        reason: e.to_string(),
    };
    PrometheusBuilder::new()
        .set_buckets_for_metric(Matcher::Suffix("_seconds".into()), SECONDS_BUCKETS)
        .map_err(bad)?
        .install_recorder()
        .map_err(bad)
}

#[cfg(test)]
mod tests {
    use std::io::{Read, Write};

    use super::*;

    fn get(addr: SocketAddr, path: &str) -> String {
        let mut s = std::net::TcpStream::connect(addr).unwrap();
        write!(
            s,
            "GET {path} HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n"
        )
        .unwrap();
        let mut out = String::new();
        s.read_to_string(&mut out).unwrap();
        out
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn the_endpoint_serves_what_the_process_records() {
        let addr = serve("127.0.0.1:0".parse().unwrap()).await.unwrap();
        metrics::counter!("mscv_test_things_total", "kind" => "a").increment(3);
        metrics::gauge!("mscv_test_level").set(2.5);
        metrics::histogram!("mscv_test_wait_seconds").record(0.003);
        let body = tokio::task::spawn_blocking(move || get(addr, "/metrics"))
            .await
            .unwrap();
        assert!(body.starts_with("HTTP/1.1 200"), "{body}");
        assert!(body.contains("text/plain; version=0.0.4"), "{body}");
        assert!(
            body.contains("mscv_test_things_total{kind=\"a\"} 3"),
            "{body}"
        );
        assert!(body.contains("mscv_test_level 2.5"), "{body}");
        assert!(
            body.contains("mscv_test_wait_seconds_bucket{le=\"0.005\"} 1"),
            "{body}"
        );
        let missing = tokio::task::spawn_blocking(move || get(addr, "/other"))
            .await
            .unwrap();
        assert!(missing.starts_with("HTTP/1.1 404"), "{missing}");
        // a second recorder in one process is refused with a clear error, not a panic
        assert!(serve("127.0.0.1:0".parse().unwrap()).await.is_err());
    }
}
