//! How long `connect` may take: every attempt ends within `CONNECT_TIMEOUT`, whichever part of
//! it stalls (name lookup, TCP, TLS), so that callers retrying with backoff ask again soon. One
//! test in its own process: it sets `MSCV_TLS_CA`, which every connection reads.

use std::path::Path;
use std::process::Command;
use std::time::Instant;

use mscv_proto::client::{CONNECT_TIMEOUT, connect};
use tokio::net::TcpListener;

#[tokio::test]
async fn an_attempt_on_a_peer_that_never_answers_its_handshake_ends_within_the_connect_timeout() {
    if Command::new("openssl").arg("version").output().is_err() {
        eprintln!("skipped: no openssl to make the test CA");
        return;
    }
    let ca = tempfile::tempdir().unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scripts/make-test-ca.sh");
    let out = Command::new(&script).arg(ca.path()).output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // SAFETY: set before this test's runtime dials anything; no other test in this process
    unsafe { std::env::set_var("MSCV_TLS_CA", ca.path().join("ca.pem")) };

    // a peer that takes the TCP connection and says nothing: the TLS handshake stalls, as a
    // lookup or a handshake does on a link that was cut
    let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let held = tokio::spawn(async move {
        let mut held = Vec::new();
        while let Ok((s, _)) = listener.accept().await {
            held.push(s);
        }
    });
    let started = Instant::now();
    let e = tokio::time::timeout(
        CONNECT_TIMEOUT * 3,
        connect(&format!("localhost:{}", addr.port())),
    )
    .await
    .expect("the attempt did not end by itself")
    .expect_err("a silent peer is no server");
    let took = started.elapsed();
    assert!(
        took >= CONNECT_TIMEOUT.mul_f64(0.9) && took < CONNECT_TIMEOUT * 2,
        "gave up after {took:?}: {e}"
    );
    assert!(e.to_string().contains("took over"), "{e}");
    held.abort();
}
