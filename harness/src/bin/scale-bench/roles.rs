//! The service roles the parent starts as children: the real replay service with no learner,
//! and a minimal policy server for the real actors. Each runs until its stdin closes.
//!
//! Apart from the load generator because these are the systems under test, started the way
//! a deployment starts them; nothing in them measures.

use std::io::Read;

use mscv_algo::{AlgoConfig, Learner};
use mscv_harness::segment_bench::{ACT, OBS};
use mscv_learner::service::{self, PolicyState};
use mscv_replay_service::ServiceConfig;

use crate::{Args, ENV, Error};

/// Lets a process hold one socket per stream.
pub(crate) fn raise_open_files() {
    let mut lim = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: getrlimit and setrlimit read and write the local struct only
    unsafe {
        if libc::getrlimit(libc::RLIMIT_NOFILE, &mut lim) == 0 && lim.rlim_cur < lim.rlim_max {
            lim.rlim_cur = lim.rlim_max;
            libc::setrlimit(libc::RLIMIT_NOFILE, &lim);
        }
    }
}

/// Resolves when stdin closes: how the parent stops a role, also when the parent dies.
fn stdin_closed() -> impl std::future::Future<Output = ()> {
    let closed = tokio::task::spawn_blocking(|| {
        let mut sink = Vec::new();
        let _ = std::io::stdin().read_to_end(&mut sink);
    });
    async move {
        let _ = closed.await;
    }
}

/// The real replay service, no learner: only policy version 0 exists, which every segment
/// here carries. TLS from `MSCV_TLS_CERT`/`MSCV_TLS_KEY` when the parent sets them.
pub(crate) fn replay_main(args: &Args) -> Result<(), Error> {
    raise_open_files();
    // the replay process's own runtime: tokio's default, one worker per core
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    rt.block_on(async {
        let config = ServiceConfig {
            run: args.run.clone(),
            shm_prefix: Some(args.prefix.clone()),
            learner_addr: String::new(),
            stats_interval_secs: 3600,
            token: (!args.token.is_empty()).then(|| args.token.clone()),
            ..Default::default()
        };
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
        println!("addr {}", listener.local_addr()?);
        mscv_replay_service::run(config, listener, stdin_closed()).await?;
        Ok(())
    })
}

/// A `PolicyService` with one freshly initialised Hopper policy (version 0), for real actors to
/// act with; TLS from the environment as every server of the project.
pub(crate) fn policy_main() -> Result<(), Error> {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()?;
    rt.block_on(async {
        let learner = Learner::new(AlgoConfig::default(), OBS, ACT, 1)?;
        let state = PolicyState::new(ENV, "trpo", &learner.snapshot()?, 4)?;
        let listener = mscv_proto::bind(None, 0).await?;
        println!("addr {}", listener.local_addr()?);
        service::serve(
            state,
            mscv_proto::Auth::new(None)?,
            listener,
            stdin_closed(),
        )
        .await?;
        Ok(())
    })
}
