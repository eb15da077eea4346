//! HTTP/2 keepalive of `connect_with`, seen on the wire: a real server (health only) behind a
//! TCP relay that counts the PING frames the client sends on an idle connection.

use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Duration;

use mscv_proto::client::{Keepalive, connect_with};
use mscv_proto::server::{self, Services};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::oneshot;
use tonic_health::pb::HealthCheckRequest;
use tonic_health::pb::health_client::HealthClient;

const PREFACE_LEN: usize = 24;
const FRAME_HEADER_LEN: usize = 9;
const PING: u8 = 0x6;
const ACK: u8 = 0x1;

/// Counts PING frames (not their ACKs) in one direction of an HTTP/2 connection: the 24-byte
/// client preface, then frames of a 9-byte header (24-bit length, type, flags, stream id) and
/// their payload.
#[derive(Default)]
struct PingCounter {
    buf: Vec<u8>,
    preface_seen: bool,
}

impl PingCounter {
    fn feed(&mut self, bytes: &[u8]) -> usize {
        self.buf.extend_from_slice(bytes);
        let mut pings = 0;
        if !self.preface_seen {
            if self.buf.len() < PREFACE_LEN {
                return 0;
            }
            self.buf.drain(..PREFACE_LEN);
            self.preface_seen = true;
        }
        while self.buf.len() >= FRAME_HEADER_LEN {
            let len = u32::from_be_bytes([0, self.buf[0], self.buf[1], self.buf[2]]) as usize;
            if self.buf.len() < FRAME_HEADER_LEN + len {
                break;
            }
            if self.buf[3] == PING && self.buf[4] & ACK == 0 {
                pings += 1;
            }
            self.buf.drain(..FRAME_HEADER_LEN + len);
        }
        pings
    }
}

/// Relays one connection to `upstream`, counting the client's PINGs into `pings`.
async fn relay(listener: TcpListener, upstream: String, pings: Arc<AtomicUsize>) {
    let (client, _) = listener.accept().await.unwrap();
    let server = TcpStream::connect(upstream).await.unwrap();
    let (mut client_rx, mut client_tx) = client.into_split();
    let (mut server_rx, mut server_tx) = server.into_split();
    let up = async move {
        let mut counter = PingCounter::default();
        let mut buf = vec![0u8; 16 * 1024];
        loop {
            let n = match client_rx.read(&mut buf).await {
                Ok(0) | Err(_) => break,
                Ok(n) => n,
            };
            pings.fetch_add(counter.feed(&buf[..n]), Ordering::Relaxed);
            if server_tx.write_all(&buf[..n]).await.is_err() {
                break;
            }
        }
    };
    let down = async move {
        let _ = tokio::io::copy(&mut server_rx, &mut client_tx).await;
    };
    tokio::join!(up, down);
}

/// Pings the client sends in `idle` after one health call, through a relay to a real server.
async fn pings_while_idle(keepalive: Option<Keepalive>, idle: Duration) -> usize {
    let listener = server::bind(None, 0).await.unwrap();
    let server_addr = listener.local_addr().unwrap().to_string();
    let (stop, stopped) = oneshot::channel::<()>();
    let served = tokio::spawn(server::serve(Services::new(), listener, async {
        let _ = stopped.await;
    }));
    let relay_listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let relay_addr = relay_listener.local_addr().unwrap().to_string();
    let pings = Arc::new(AtomicUsize::new(0));
    let relayed = tokio::spawn(relay(relay_listener, server_addr, pings.clone()));

    let channel = connect_with(&relay_addr, keepalive).await.unwrap();
    let mut health = HealthClient::new(channel.clone());
    health
        .check(HealthCheckRequest {
            service: String::new(),
        })
        .await
        .unwrap();
    tokio::time::sleep(idle).await;
    let n = pings.load(Ordering::Relaxed);
    drop(health);
    drop(channel);
    let _ = stop.send(());
    let _ = tokio::time::timeout(Duration::from_secs(10), served).await;
    relayed.abort();
    n
}

#[test]
fn the_ping_counter_reads_frames_split_anywhere() {
    let mut wire = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n".to_vec();
    // SETTINGS (empty), PING, PING ACK, DATA of 3 bytes, PING
    for (kind, flags, len) in [
        (0x4, 0, 0),
        (PING, 0, 8),
        (PING, ACK, 8),
        (0x0, 0, 3),
        (PING, 0, 8),
    ] {
        wire.extend_from_slice(&[0, 0, len as u8, kind, flags, 0, 0, 0, 0]);
        wire.extend(std::iter::repeat_n(0xAB, len));
    }
    for chunk in [1, 5, 9, 17, wire.len()] {
        let mut c = PingCounter::default();
        let n: usize = wire.chunks(chunk).map(|b| c.feed(b)).sum();
        assert_eq!(n, 2, "chunks of {chunk}");
    }
}

#[tokio::test]
async fn a_client_with_keepalive_pings_an_idle_connection_and_one_without_does_not() {
    let idle = Duration::from_millis(1200);
    let keepalive = Keepalive {
        interval: Duration::from_millis(200),
        timeout: Duration::from_secs(5),
    };
    let with = pings_while_idle(Some(keepalive), idle).await;
    let without = pings_while_idle(None, idle).await;
    // 6 intervals fit; a loaded machine may delay a few
    assert!(
        (3..=8).contains(&with),
        "{with} pings in {idle:?} at one per 200 ms"
    );
    assert_eq!(without, 0, "no keepalive, no pings");
}
