//! The log lines of the code under test, in the test's captured output (shown when it fails).

/// Sends the process's `tracing` events to the test writer, filtered by `RUST_LOG` or else by
/// `default_filter`; the first call in a test process wins, later ones change nothing.
pub fn init_logs(default_filter: &str) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default_filter));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_test_writer()
        .try_init();
}
