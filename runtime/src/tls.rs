//! TLS for traffic between hosts: tonic over rustls, with certificates from PEM files that
//! every process finds through the same environment variables (as `MSCV_GRPC_KEEPALIVE_SECS`),
//! so that a cluster turns it on in one place:
//!
//! - `MSCV_TLS_CERT` and `MSCV_TLS_KEY`: every gRPC server of the process serves TLS with this
//!   certificate chain and private key (both or neither);
//! - `MSCV_TLS_CA`: every client verifies the servers it dials against this CA certificate and
//!   dials `https://` (an address given as `host:port`); `MSCV_TLS_DOMAIN` names the server
//!   name to verify when it differs from the host dialed (e.g. a certificate for `replay`
//!   reached at `10.0.0.5`).
//!
//! - `MSCV_TLS_CLIENT_CA` (mutual TLS, optional): every server also asks each client for a
//!   certificate and refuses the handshake unless one signed by this CA is shown; clients show
//!   theirs with `MSCV_TLS_CLIENT_CERT` and `MSCV_TLS_CLIENT_KEY` (both or neither).
//!
//! TLS encrypts and authenticates the server (with mutual TLS, the client's host too); the
//! caller's bearer token still decides what it may call (its role). `scripts/make-test-ca.sh`
//! makes a throwaway CA, a server and a client certificate for tests and trials.

use std::path::PathBuf;

use tonic::transport::{Certificate, ClientTlsConfig, Identity, ServerTlsConfig};

use crate::Error;

fn var(name: &'static str) -> Option<String> {
    std::env::var(name).ok().filter(|v| !v.is_empty())
}

fn read(name: &'static str, path: &str) -> Result<Vec<u8>, Error> {
    std::fs::read(PathBuf::from(path)).map_err(|e| Error::BadSetting {
        name,
        reason: format!("cannot read {path}: {e}"),
    })
}

/// The servers' TLS identity from `MSCV_TLS_CERT` and `MSCV_TLS_KEY`, and with
/// `MSCV_TLS_CLIENT_CA` the CA every client's certificate must be signed by; `None` when
/// neither certificate nor key is set.
pub fn server_config() -> Result<Option<ServerTlsConfig>, Error> {
    let client_ca = var("MSCV_TLS_CLIENT_CA");
    match (var("MSCV_TLS_CERT"), var("MSCV_TLS_KEY")) {
        (None, None) if client_ca.is_some() => Err(Error::BadSetting {
            name: "MSCV_TLS_CLIENT_CA",
            reason: "asks clients for certificates over TLS, but without MSCV_TLS_CERT and \
                     MSCV_TLS_KEY the servers serve no TLS: set both"
                .into(),
        }),
        (None, None) => Ok(None),
        (Some(cert), Some(key)) => {
            let identity =
                Identity::from_pem(read("MSCV_TLS_CERT", &cert)?, read("MSCV_TLS_KEY", &key)?);
            let mut config = ServerTlsConfig::new().identity(identity);
            if let Some(ca) = client_ca {
                // required, not optional: a client without a certificate fails the handshake
                config = config
                    .client_ca_root(Certificate::from_pem(read("MSCV_TLS_CLIENT_CA", &ca)?))
                    .client_auth_optional(false);
            }
            Ok(Some(config))
        }
        _ => Err(Error::BadSetting {
            name: "MSCV_TLS_CERT",
            reason: "MSCV_TLS_CERT and MSCV_TLS_KEY go together: set both or neither".into(),
        }),
    }
}

/// The clients' TLS settings from `MSCV_TLS_CA` (and `MSCV_TLS_DOMAIN`) for a server at
/// `host`; `None` when `MSCV_TLS_CA` is not set.
pub fn client_config(host: &str) -> Result<Option<ClientTlsConfig>, Error> {
    let Some(ca) = var("MSCV_TLS_CA") else {
        return Ok(None);
    };
    let domain = var("MSCV_TLS_DOMAIN").unwrap_or_else(|| host.to_string());
    let mut config = ClientTlsConfig::new()
        .ca_certificate(Certificate::from_pem(read("MSCV_TLS_CA", &ca)?))
        .domain_name(domain);
    if let Some(identity) = client_identity()? {
        config = config.identity(identity);
    }
    Ok(Some(config))
}

/// The clients' own certificate for mutual TLS, from `MSCV_TLS_CLIENT_CERT` and
/// `MSCV_TLS_CLIENT_KEY`; `None` when neither is set.
fn client_identity() -> Result<Option<Identity>, Error> {
    match (var("MSCV_TLS_CLIENT_CERT"), var("MSCV_TLS_CLIENT_KEY")) {
        (None, None) => Ok(None),
        (Some(cert), Some(key)) => Ok(Some(Identity::from_pem(
            read("MSCV_TLS_CLIENT_CERT", &cert)?,
            read("MSCV_TLS_CLIENT_KEY", &key)?,
        ))),
        _ => Err(Error::BadSetting {
            name: "MSCV_TLS_CLIENT_CERT",
            reason: "MSCV_TLS_CLIENT_CERT and MSCV_TLS_CLIENT_KEY go together: set both or \
                     neither"
                .into(),
        }),
    }
}

/// For processes that talk only to one another with the same environment (`learner --actors`
/// and its children): TLS on both ends or on neither. Servers with a certificate and clients
/// without a CA (or the other way round) cannot reach each other, and would fail later with
/// transport errors that do not say why.
pub fn check_same_on_both_ends() -> Result<(), Error> {
    let serves = var("MSCV_TLS_CERT").is_some() || var("MSCV_TLS_KEY").is_some();
    match (serves, client_enabled()) {
        (true, false) => Err(Error::BadSetting {
            name: "MSCV_TLS_CA",
            reason:
                "MSCV_TLS_CERT/MSCV_TLS_KEY make this cluster's servers serve TLS, but without \
                     MSCV_TLS_CA its own processes would dial them in plaintext: set MSCV_TLS_CA \
                     to the certificate of the CA that signed MSCV_TLS_CERT"
                    .into(),
        }),
        (false, true) => Err(Error::BadSetting {
            name: "MSCV_TLS_CERT",
            reason: "MSCV_TLS_CA makes this cluster's processes dial TLS, but without \
                     MSCV_TLS_CERT and MSCV_TLS_KEY its servers answer in plaintext: set both, \
                     or unset MSCV_TLS_CA"
                .into(),
        }),
        _ if var("MSCV_TLS_CLIENT_CA").is_some() && var("MSCV_TLS_CLIENT_CERT").is_none() => {
            Err(Error::BadSetting {
                name: "MSCV_TLS_CLIENT_CERT",
                reason: "MSCV_TLS_CLIENT_CA makes this cluster's servers ask every client for a \
                         certificate, but its own processes would show none: set \
                         MSCV_TLS_CLIENT_CERT and MSCV_TLS_CLIENT_KEY to a certificate signed \
                         by that CA"
                    .into(),
            })
        }
        _ => Ok(()),
    }
}

/// Whether clients dial TLS (`MSCV_TLS_CA` is set).
pub fn client_enabled() -> bool {
    var("MSCV_TLS_CA").is_some()
}
