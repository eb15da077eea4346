//! `grpc-health`: asks a server's `grpc.health.v1.Health` service whether it is serving, and
//! exits 0 when it is. Made for container health checks and scripts, where no gRPC tool is
//! installed: every `mscv.v1` server carries the health service.

use std::process::ExitCode;
use std::time::Duration;

use clap::Parser;
use mscv_proto::server::HealthStatus as ServingStatus;

/// Exits 0 when the server at ADDR reports SERVING, 1 when it answers anything else, 2 when it
/// cannot be reached in time. Prints the status either way.
#[derive(Debug, Parser)]
#[command(name = "grpc-health", version)]
struct Cli {
    /// The server, `host:port` or a full `http://` URI.
    addr: String,
    /// The service to ask about, e.g. `mscv.v1.PolicyService`; empty asks about the server as a
    /// whole.
    #[arg(long, default_value = "")]
    service: String,
    /// Give up after this many milliseconds, connecting included.
    #[arg(long, default_value_t = 2000)]
    timeout_ms: u64,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let runtime = match tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
    {
        Ok(rt) => rt,
        Err(e) => {
            eprintln!("grpc-health: cannot start a runtime: {e}");
            return ExitCode::from(2);
        }
    };
    let timeout = Duration::from_millis(cli.timeout_ms);
    let answer = runtime.block_on(async {
        tokio::time::timeout(timeout, async {
            mscv_proto::server::health_status(&cli.addr, &cli.service)
                .await
                .map_err(|e| e.to_string())
        })
        .await
    });
    let what = if cli.service.is_empty() {
        cli.addr.clone()
    } else {
        format!("{} at {}", cli.service, cli.addr)
    };
    match answer {
        Ok(Ok(ServingStatus::Serving)) => {
            println!("{what}: SERVING");
            ExitCode::SUCCESS
        }
        Ok(Ok(status)) => {
            println!("{what}: {}", status.as_str_name());
            ExitCode::from(1)
        }
        Ok(Err(e)) => {
            println!("{what}: unreachable: {e}");
            ExitCode::from(2)
        }
        Err(_) => {
            println!("{what}: no answer in {} ms", cli.timeout_ms);
            ExitCode::from(2)
        }
    }
}
