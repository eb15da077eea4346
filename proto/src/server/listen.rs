//! Where a server listens: a fresh socket on [`bind`]'s address (loopback unless told
//! otherwise), or the listening socket a supervisor passed down ([`inherited_listener`]), and
//! [`check_exposure`], which refuses an unauthenticated server beyond loopback.
//!
//! Everything about the socket before the first call arrives, apart from what is served on
//! it.

use std::net::{IpAddr, Ipv4Addr, SocketAddr};

use tokio::net::TcpListener;
use tracing::info;

use crate::error::Error;

/// Where servers listen unless told otherwise: the services are unauthenticated for reads, so
/// exposing them beyond the machine is an explicit choice.
pub const DEFAULT_HOST: IpAddr = IpAddr::V4(Ipv4Addr::LOCALHOST);

/// The address [`bind`] listens on: `host`, or [`DEFAULT_HOST`] (loopback) when `None`.
pub fn listen_addr(host: Option<IpAddr>, port: u16) -> SocketAddr {
    SocketAddr::new(host.unwrap_or(DEFAULT_HOST), port)
}

/// Binds a listener on `127.0.0.1:port`, or on `host:port` when a host is given (e.g.
/// `0.0.0.0` to accept remote actors). Port 0 picks a free port; ask the listener which.
pub async fn bind(host: Option<IpAddr>, port: u16) -> Result<TcpListener, Error> {
    let addr = listen_addr(host, port);
    TcpListener::bind(addr)
        .await
        .map_err(|source| Error::Bind { addr, source })
}

/// Refuses to serve without access control on an address beyond loopback, unless
/// `allow_open` says that is meant: anyone who can reach the port could otherwise take
/// batches, publish policies, insert segments or publish models. `protected` is whether the
/// server checks credentials ([`super::Auth::is_enabled`]). The reason, for the config error.
pub fn check_exposure(host: IpAddr, protected: bool, allow_open: bool) -> Result<(), String> {
    if host.is_loopback() || protected || allow_open {
        return Ok(());
    }
    Err(format!(
        "listening on {host} (beyond loopback) without credentials would let anyone who \
         reaches it change state: give credentials (--token-file, and for servers the role \
         files: --learner-token-file, --trainer-token-file, --actor-tokens-file), listen on \
         loopback, or set allow_open = true (--allow-open) to run open on purpose"
    ))
}

/// The file descriptor a supervisor hands a child's listening socket on (`--listen-fd`).
pub const INHERITED_LISTENER_FD: i32 = 3;

/// The listening TCP socket this process inherited as file descriptor `fd` (`--listen-fd`).
///
/// The local cluster's supervisor binds each child's port itself and passes the socket down, so
/// that a port 0 has no race between choosing it and listening on it, a restarted child serves
/// on the same port, and clients that dial it while the child restarts wait in the socket's
/// backlog instead of being refused. The descriptor is checked to be a listening stream socket
/// before it is taken over: a number that names something else (nothing was passed, and the
/// runtime opened that descriptor for itself) is an error, not a stolen file.
pub fn inherited_listener(fd: i32) -> Result<TcpListener, Error> {
    use std::os::fd::FromRawFd;
    let bad = |reason: String| Error::InheritedListener { fd, reason };
    let flag = |opt: libc::c_int| -> Result<libc::c_int, Error> {
        let mut value: libc::c_int = 0;
        let mut len = std::mem::size_of::<libc::c_int>() as libc::socklen_t;
        // SAFETY: getsockopt writes at most `len` bytes into `value`, which lives on this stack
        // frame; on a descriptor that is not a socket it fails and writes nothing.
        let rc = unsafe {
            libc::getsockopt(
                fd,
                libc::SOL_SOCKET,
                opt,
                (&mut value as *mut libc::c_int).cast(),
                &mut len,
            )
        };
        if rc == 0 {
            Ok(value)
        } else {
            Err(bad(std::io::Error::last_os_error().to_string()))
        }
    };
    if fd < 0 {
        return Err(bad("a descriptor is never negative".into()));
    }
    if flag(libc::SO_TYPE)? != libc::SOCK_STREAM {
        return Err(bad("not a stream socket".into()));
    }
    let domain = flag(libc::SO_DOMAIN)?;
    if domain != libc::AF_INET && domain != libc::AF_INET6 {
        return Err(bad("not a TCP socket".into()));
    }
    if flag(libc::SO_ACCEPTCONN)? == 0 {
        return Err(bad("the socket does not listen".into()));
    }
    // SAFETY: `fd` is an open listening TCP socket (checked above) that nothing in this process
    // owns: it was inherited across exec, and this function is called once, at start-up.
    let std_listener = unsafe { std::net::TcpListener::from_raw_fd(fd) };
    std_listener
        .set_nonblocking(true)
        .map_err(|e| bad(e.to_string()))?;
    TcpListener::from_std(std_listener).map_err(|e| bad(e.to_string()))
}

/// The listener a server binary serves on: the inherited socket `listen_fd` when a supervisor
/// passed one (`--listen-fd`), else a new one bound on `addr`.
pub async fn listen(addr: SocketAddr, listen_fd: Option<i32>) -> Result<TcpListener, Error> {
    match listen_fd {
        Some(fd) => {
            let listener = inherited_listener(fd)?;
            if let Ok(got) = listener.local_addr()
                && got != addr
            {
                info!(%got, configured = %addr, "serving on the inherited socket, not the configured address");
            }
            Ok(listener)
        }
        None => TcpListener::bind(addr)
            .await
            .map_err(|source| Error::Bind { addr, source }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn beyond_loopback_needs_a_token_or_an_explicit_open() {
        let any: IpAddr = "0.0.0.0".parse().unwrap();
        let lan: IpAddr = "10.1.2.3".parse().unwrap();
        let v6: IpAddr = "::1".parse().unwrap();
        assert!(check_exposure(DEFAULT_HOST, false, false).is_ok());
        assert!(check_exposure(v6, false, false).is_ok());
        for host in [any, lan] {
            let e = check_exposure(host, false, false).unwrap_err();
            assert!(
                e.contains("--token-file") && e.contains("allow_open"),
                "{e}"
            );
            assert!(check_exposure(host, true, false).is_ok());
            assert!(check_exposure(host, false, true).is_ok());
        }
    }

    #[tokio::test]
    async fn an_inherited_listener_serves_and_anything_else_is_refused() {
        use std::os::fd::{AsRawFd, IntoRawFd};
        let std_listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        let addr = std_listener.local_addr().unwrap();
        let listener = inherited_listener(std_listener.into_raw_fd()).unwrap();
        assert_eq!(listener.local_addr().unwrap(), addr);
        let (accepted, dialed) =
            tokio::join!(listener.accept(), tokio::net::TcpStream::connect(addr));
        accepted.unwrap();
        let dialed = dialed.unwrap();

        // a connected socket, a file, a closed descriptor and a negative one: errors, and the
        // descriptor stays its owner's
        let file = std::fs::File::open("/proc/self/status").unwrap();
        let connected = dialed.into_std().unwrap();
        for (fd, why) in [
            (connected.as_raw_fd(), "does not listen"),
            (file.as_raw_fd(), "non-socket"),
            (1_000_000, "Bad file descriptor"),
            (-1, "negative"),
        ] {
            let err = inherited_listener(fd).unwrap_err().to_string();
            assert!(err.contains(why), "fd {fd}: {err}");
        }
        let udp = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        let err = inherited_listener(udp.as_raw_fd()).unwrap_err().to_string();
        assert!(err.contains("not a stream socket"), "{err}");
        // still usable by their owners
        assert!(file.metadata().is_ok());
        assert!(connected.local_addr().is_ok());
    }

    #[test]
    fn listen_addr_defaults_to_loopback() {
        assert_eq!(
            listen_addr(None, 7000),
            "127.0.0.1:7000".parse::<SocketAddr>().unwrap()
        );
        let any: IpAddr = "0.0.0.0".parse().unwrap();
        assert_eq!(listen_addr(Some(any), 7000).ip(), any);
    }
}
