//! Mutual TLS: a server with `MSCV_TLS_CLIENT_CA` answers only clients that show a certificate
//! signed by that CA (`MSCV_TLS_CLIENT_CERT`/`MSCV_TLS_CLIENT_KEY`): not a TLS client without
//! one, not one with a certificate of another CA. The certificates come from
//! `scripts/make-test-ca.sh`. One test in its own process, because the settings are
//! environment variables every connection reads.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use mscv_proto::server::{self, HealthStatus, Services};
use mscv_test_kit::wait_for_async;

fn set(name: &str, value: Option<&Path>) {
    // SAFETY: set while no other thread of this test reads the environment (the server read
    // its settings when it started; clients read theirs when they connect, after this)
    unsafe {
        match value {
            Some(v) => std::env::set_var(name, v),
            None => std::env::remove_var(name),
        }
    }
}

fn make_ca(dir: &Path) {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scripts/make-test-ca.sh");
    let out = Command::new(&script)
        .arg(dir)
        .output()
        .unwrap_or_else(|e| panic!("{}: {e}", script.display()));
    assert!(
        out.status.success(),
        "make-test-ca.sh failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_mutual_tls_server_answers_only_clients_with_a_certificate_of_its_client_ca() {
    if Command::new("openssl").arg("version").output().is_err() {
        eprintln!("skipped: no openssl to make the test CA");
        return;
    }
    let root = tempfile::tempdir().unwrap();
    let (ours, theirs): (PathBuf, PathBuf) = (root.path().join("ours"), root.path().join("theirs"));
    make_ca(&ours);
    make_ca(&theirs);
    for v in [
        "MSCV_TLS_CERT",
        "MSCV_TLS_KEY",
        "MSCV_TLS_CA",
        "MSCV_TLS_DOMAIN",
        "MSCV_TLS_CLIENT_CA",
        "MSCV_TLS_CLIENT_CERT",
        "MSCV_TLS_CLIENT_KEY",
    ] {
        set(v, None);
    }

    // asking clients for certificates without serving TLS is refused, not ignored
    set("MSCV_TLS_CLIENT_CA", Some(&ours.join("ca.pem")));
    let listener = mscv_proto::bind(None, 0).await.unwrap();
    let e = server::serve(Services::new(), listener, std::future::pending())
        .await
        .unwrap_err();
    assert!(e.to_string().contains("MSCV_TLS_CERT"), "{e}");

    set("MSCV_TLS_CERT", Some(&ours.join("server.pem")));
    set("MSCV_TLS_KEY", Some(&ours.join("server.key")));
    let listener = mscv_proto::bind(None, 0).await.unwrap();
    let addr = listener.local_addr().unwrap().to_string();
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let served = tokio::spawn(server::serve(Services::new(), listener, async move {
        let _ = stopped.await;
    }));
    set("MSCV_TLS_CA", Some(&ours.join("ca.pem")));
    set("MSCV_TLS_CLIENT_CERT", Some(&ours.join("client.pem")));
    set("MSCV_TLS_CLIENT_KEY", Some(&ours.join("client.key")));
    let status = wait_for_async("a mutual TLS answer", Duration::from_secs(10), async || {
        server::health_status(&addr, "").await
    })
    .await;
    assert_eq!(status, HealthStatus::Serving);
    set("MSCV_TLS_CERT", None);
    set("MSCV_TLS_KEY", None);
    set("MSCV_TLS_CLIENT_CA", None);

    // a TLS client that shows no certificate
    set("MSCV_TLS_CLIENT_CERT", None);
    set("MSCV_TLS_CLIENT_KEY", None);
    assert!(server::health_status(&addr, "").await.is_err());
    // one that shows a certificate of another CA
    set("MSCV_TLS_CLIENT_CERT", Some(&theirs.join("client.pem")));
    set("MSCV_TLS_CLIENT_KEY", Some(&theirs.join("client.key")));
    assert!(server::health_status(&addr, "").await.is_err());
    // half a client identity is refused before dialing
    set("MSCV_TLS_CLIENT_KEY", None);
    let e = server::health_status(&addr, "").await.unwrap_err();
    let said = mscv_runtime::backoff::error_chain(&e);
    assert!(said.contains("MSCV_TLS_CLIENT_KEY"), "{said}");
    // and ours again still works
    set("MSCV_TLS_CLIENT_CERT", Some(&ours.join("client.pem")));
    set("MSCV_TLS_CLIENT_KEY", Some(&ours.join("client.key")));
    assert_eq!(
        server::health_status(&addr, "").await.unwrap(),
        HealthStatus::Serving
    );
    for v in ["MSCV_TLS_CA", "MSCV_TLS_CLIENT_CERT", "MSCV_TLS_CLIENT_KEY"] {
        set(v, None);
    }

    stop.send(()).unwrap();
    tokio::time::timeout(Duration::from_secs(10), served)
        .await
        .unwrap()
        .unwrap()
        .unwrap();
}
