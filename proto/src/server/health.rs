//! The gRPC health service from both ends: [`health_status`], what a client (the
//! `grpc-health` probe) asks a server, and `set_health`, how [`super::serve`] reports its
//! services.
//!
//! Apart from serving so that the probe's side does not depend on how a server is assembled.

use tonic_health::ServingStatus;

use crate::error::Error;

/// A server's answer on the gRPC health service.
pub use tonic_health::pb::health_check_response::ServingStatus as HealthStatus;

/// What the gRPC health service at `addr` says of `service` ("" for the whole server); an
/// error (NotReady, with the status or transport failure) when it does not answer.
pub async fn health_status(addr: &str, service: &str) -> Result<HealthStatus, Error> {
    use tonic_health::pb::HealthCheckRequest;
    use tonic_health::pb::health_client::HealthClient;
    let channel = crate::connect(addr).await?;
    let reply = HealthClient::new(channel)
        .check(HealthCheckRequest {
            service: service.to_string(),
        })
        .await
        .map_err(|s| {
            Error::NotReady(format!(
                "health check: {}: {}",
                s.code(),
                mscv_runtime::backoff::status_chain(&s)
            ))
        })?;
    Ok(reply.into_inner().status())
}

/// Sets the health status of every named service, and of the whole server ("") too when
/// `whole` is set.
pub(super) async fn set_health(
    reporter: &tonic_health::server::HealthReporter,
    names: &[&'static str],
    status: ServingStatus,
    whole: bool,
) {
    if whole {
        reporter.set_service_status("", status).await;
    }
    for name in names {
        reporter.set_service_status(*name, status).await;
    }
}
