//! TLS between hosts: a server with `MSCV_TLS_CERT`/`MSCV_TLS_KEY` answers a client that trusts
//! its CA (`MSCV_TLS_CA`) and no other: not a client of another CA, not a plaintext one. The
//! certificates come from `scripts/make-test-ca.sh`. One test in its own process, because the
//! settings are environment variables every connection reads.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use mscv_proto::server::{self, HealthStatus, Services};
use mscv_runtime::backoff::error_chain;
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

fn make_ca(dir: &Path) -> bool {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scripts/make-test-ca.sh");
    match Command::new(&script).arg(dir).output() {
        Ok(out) if out.status.success() => true,
        Ok(out) => panic!(
            "make-test-ca.sh failed: {}",
            String::from_utf8_lossy(&out.stderr)
        ),
        Err(e) => panic!("{}: {e}", script.display()),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_tls_server_answers_clients_of_its_ca_and_no_others() {
    if Command::new("openssl").arg("version").output().is_err() {
        eprintln!("skipped: no openssl to make the test CA");
        return;
    }
    let root = tempfile::tempdir().unwrap();
    let (ours, theirs): (PathBuf, PathBuf) = (root.path().join("ours"), root.path().join("theirs"));
    assert!(make_ca(&ours) && make_ca(&theirs));
    for v in [
        "MSCV_TLS_CERT",
        "MSCV_TLS_KEY",
        "MSCV_TLS_CA",
        "MSCV_TLS_DOMAIN",
    ] {
        set(v, None);
    }

    // half a server identity is refused, not served in plaintext
    set("MSCV_TLS_CERT", Some(&ours.join("server.pem")));
    let listener = mscv_proto::bind(None, 0).await.unwrap();
    let e = server::serve(Services::new(), listener, std::future::pending())
        .await
        .unwrap_err();
    assert!(e.to_string().contains("MSCV_TLS_KEY"), "{e}");

    set("MSCV_TLS_KEY", Some(&ours.join("server.key")));
    let listener = mscv_proto::bind(None, 0).await.unwrap();
    let addr = listener.local_addr().unwrap().to_string();
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let served = tokio::spawn(server::serve(Services::new(), listener, async move {
        let _ = stopped.await;
    }));
    // the server has read its settings once its health service answers TLS
    set("MSCV_TLS_CA", Some(&ours.join("ca.pem")));
    let status = wait_for_async("a TLS answer", Duration::from_secs(10), async || {
        server::health_status(&addr, "").await
    })
    .await;
    assert_eq!(status, HealthStatus::Serving);
    set("MSCV_TLS_CERT", None);
    set("MSCV_TLS_KEY", None);

    // a CA the server's certificate is not signed by
    set("MSCV_TLS_CA", Some(&theirs.join("ca.pem")));
    let e = server::health_status(&addr, "").await.unwrap_err();
    let said = error_chain(&e);
    assert!(said.contains("MSCV_TLS_DOMAIN"), "other CA: {said}");
    // a name the certificate is not for
    set("MSCV_TLS_CA", Some(&ours.join("ca.pem")));
    set("MSCV_TLS_DOMAIN", Some(Path::new("elsewhere.example")));
    assert!(server::health_status(&addr, "").await.is_err());
    set("MSCV_TLS_DOMAIN", None);
    // plaintext, told what to do about it
    set("MSCV_TLS_CA", None);
    let e = server::health_status(&addr, "").await.unwrap_err();
    let said = error_chain(&e);
    assert!(said.contains("set MSCV_TLS_CA"), "plaintext client: {said}");
    // a TLS client of a plaintext server, told so too
    let listener = mscv_proto::bind(None, 0).await.unwrap();
    let plain_addr = listener.local_addr().unwrap().to_string();
    let (stop_plain, stopped) = tokio::sync::oneshot::channel::<()>();
    let served_plain = tokio::spawn(server::serve(Services::new(), listener, async move {
        let _ = stopped.await;
    }));
    wait_for_async("a plaintext answer", Duration::from_secs(10), async || {
        server::health_status(&plain_addr, "").await
    })
    .await;
    set("MSCV_TLS_CA", Some(&ours.join("ca.pem")));
    let e = server::health_status(&plain_addr, "").await.unwrap_err();
    let said = error_chain(&e);
    assert!(
        said.contains("unset MSCV_TLS_CA"),
        "TLS client of plaintext: {said}"
    );
    stop_plain.send(()).unwrap();
    served_plain.await.unwrap().unwrap();
    // and the right CA again still works
    set("MSCV_TLS_CA", Some(&ours.join("ca.pem")));
    assert_eq!(
        server::health_status(&addr, "").await.unwrap(),
        HealthStatus::Serving
    );
    set("MSCV_TLS_CA", None);

    stop.send(()).unwrap();
    tokio::time::timeout(Duration::from_secs(10), served)
        .await
        .unwrap()
        .unwrap()
        .unwrap();
}
