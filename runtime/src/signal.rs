//! The one way every process learns it should stop: SIGINT or SIGTERM.

use std::future::Future;

/// A future that resolves at the first SIGINT or SIGTERM. The handlers are installed by this
/// call, not when the future is first polled, so that a process that calls it before anything
/// else (inside a tokio runtime) also shuts down cleanly on a signal during start-up.
pub fn shutdown_signal() -> std::io::Result<impl Future<Output = ()> + Send + 'static> {
    use tokio::signal::unix::{SignalKind, signal};
    let mut term = signal(SignalKind::terminate())?;
    let mut int = signal(SignalKind::interrupt())?;
    Ok(async move {
        tokio::select! {
            _ = term.recv() => {}
            _ = int.recv() => {}
        }
    })
}
