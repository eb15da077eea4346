//! How every process logs: tracing to stderr, filtered by `RUST_LOG` (default `info`), colored
//! only on a terminal and without `NO_COLOR` (so that log files stay plain text), as text or as
//! one JSON object per line.

use std::io::IsTerminal;

use tracing_subscriber::EnvFilter;

/// The `--log-format` of every binary.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, clap::ValueEnum)]
pub enum LogFormat {
    #[default]
    Text,
    Json,
}

/// The logging flags of every binary, for `#[command(flatten)]`.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct LogArgs {
    /// Log format on stderr (`RUST_LOG` sets the level; default info).
    #[arg(long, value_enum, default_value_t = LogFormat::Text)]
    pub log_format: LogFormat,
}

impl LogArgs {
    /// [`init_tracing`] with these flags.
    pub fn init(&self) {
        init_tracing(self.log_format);
    }
}

/// Installs the process's tracing subscriber; call once, first thing in `main`.
pub fn init_tracing(format: LogFormat) {
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info"));
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal() && std::env::var_os("NO_COLOR").is_none());
    match format {
        LogFormat::Text => builder.init(),
        LogFormat::Json => builder.json().init(),
    }
}
