//! The real replay service, run inside this process for the phases that measure it: started
//! on loopback with a run and iceoryx2 prefix of its own, asked for its counts over one kept
//! connection, and stopped.
//!
//! Shared by the shared-memory and gRPC phases into the service, so that both measure the
//! same server set up the same way.

use std::time::Duration;

use mscv_proto::client::{self, BearerToken};
use mscv_proto::v1;
use mscv_replay_service::ServiceConfig;
use tokio::runtime::Runtime;

use crate::Error;

/// The real replay service on 127.0.0.1:0 in this process, with a run and iceoryx2 prefix of its
/// own and no learner (so only policy version 0 exists, which every benchmark segment carries).
pub(crate) struct Service {
    pub(crate) config: ServiceConfig,
    pub(crate) addr: String,
    client: client::ReplayClient,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    task: tokio::task::JoinHandle<Result<(), mscv_replay_service::ServiceError>>,
}

impl Service {
    pub(crate) fn start(rt: &Runtime, tag: &str) -> Result<Service, Error> {
        let pid = std::process::id();
        let config = ServiceConfig {
            run: format!("bench-{tag}-{pid}"),
            shm_prefix: Some(format!("iox2_bs{pid}{tag}_")),
            learner_addr: String::new(),
            stats_interval_secs: 3600,
            ..Default::default()
        };
        let listener = rt.block_on(tokio::net::TcpListener::bind("127.0.0.1:0"))?;
        let addr = listener.local_addr()?.to_string();
        let (tx, rx) = tokio::sync::oneshot::channel();
        let task = rt.spawn(mscv_replay_service::run(config.clone(), listener, async {
            let _ = rx.await;
        }));
        // the service subscribes before it serves: an answer means both are up
        let mut tries = 0;
        let client = loop {
            let answered = rt.block_on(async {
                let channel = client::connect(&addr).await.ok()?;
                let mut c = client::replay_client(channel, BearerToken::default());
                c.stats(v1::ReplayStatsRequest {}).await.ok()?;
                Some(c)
            });
            if let Some(c) = answered {
                break c;
            }
            tries += 1;
            if tries > 200 {
                return Err("replay service did not come up".into());
            }
            std::thread::sleep(Duration::from_millis(25));
        };
        Ok(Service {
            config,
            addr,
            client,
            stop: Some(tx),
            task,
        })
    }

    /// Segments accepted and rejected so far, over the one connection kept for it.
    pub(crate) fn accepted(&self, rt: &Runtime) -> Result<(u64, u64), Error> {
        let mut c = self.client.clone();
        let s = rt
            .block_on(c.stats(v1::ReplayStatsRequest {}))?
            .into_inner();
        Ok((s.accepted_segments, s.rejected_segments))
    }

    pub(crate) fn stop(mut self, rt: &Runtime) -> Result<(), Error> {
        if let Some(tx) = self.stop.take() {
            let _ = tx.send(());
        }
        rt.block_on(async {
            match tokio::time::timeout(Duration::from_secs(10), self.task).await {
                Ok(Ok(r)) => r.map_err(Error::from),
                Ok(Err(e)) => Err(e.into()),
                Err(_) => Err("replay service did not stop".into()),
            }
        })
    }
}
