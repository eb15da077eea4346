//! The replay process's configuration: one struct with defaults in code, loadable from TOML,
//! overridable by flags ([`ServiceArgs`]), validated once by [`ServiceConfig::validate`].

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use mscv_envs::EnvId;
use mscv_replay::shm::ChannelConfig;
use mscv_replay::{DataBounds, RateLimiter, RateLimiterConfig, ReplayConfig};
use serde::{Deserialize, Serialize};

use crate::backoff::BackoffConfig;
use crate::error::ServiceError;

/// Everything the replay process is told. Field defaults are the distributed topology's
/// defaults: loopback addresses, run `mscv`, Hopper-v5.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ServiceConfig {
    /// Where `ReplayService` listens. Loopback by default: inserting needs no token unless one
    /// is set, so listening beyond the machine is an explicit choice.
    pub listen: SocketAddr,
    /// Run name; the shared-memory segment service is `mscv/<run>/segments`. Actors of the run
    /// must use the same name.
    pub run: String,
    /// Prefix of iceoryx2's files; absent keeps iceoryx2's own. Runs under different prefixes
    /// cannot see each other at all, dead-node cleanup included.
    pub shm_prefix: Option<String>,
    /// The task; it fixes the observation and action sizes every segment must have.
    pub env: EnvId,
    /// Most steps held; the oldest segments go first.
    pub capacity_steps: usize,
    /// Segments acted by a policy more than this many versions behind the learner's newest are
    /// refused, and so are batch requests for such a version.
    pub max_staleness: u64,
    /// One token for every role (inserting, taking batches, sampling), as in earlier
    /// versions; prefer the role files of `[access]`. `MSCV_TOKEN` on the command line.
    pub token: Option<String>,
    /// Who may call what (`[access]`): the actor tokens and the ids each may insert under, the
    /// learner's credential (GetBatch), the model trainer's (sampling), a read token. Files,
    /// holding tokens or their `sha256:` digests (mscv_proto::server::AccessConfig).
    pub access: mscv_proto::server::AccessConfig,
    /// The learner's `PolicyService`, watched for new policy versions. Empty: watch nothing, and
    /// only version 0 is ever announced.
    pub learner_addr: String,
    /// When `SampleWindows` and `SampleTransitions` may draw (Reverb's rate limiters; inserts
    /// and sizes count steps, samples count windows or transitions). Only the sampling side is
    /// enforced: inserts are never held back, so the on-policy learner never waits on the model
    /// trainer.
    pub rate_limiter: RateLimiterConfig,
    /// How long a segment of a version the learner has not announced yet waits for the
    /// announcement before it is refused. Actors and replay learn of a version through separate
    /// streams, so an actor may act with it before replay hears of it: a moment in steady
    /// state, but after a learner restart each side reconnects on its own backoff (at most 5 s
    /// between attempts, and an attempt may take 5 s), and a learner resumed between
    /// checkpoints publishes a new version at once. The default, 15 s, covers that with room;
    /// with 2 s a swarm's local actor had 17 segments refused when it reconnected first.
    pub future_hold_ms: u64,
    /// Seconds between two stats lines in the log.
    pub stats_interval_secs: u64,
    /// Reconnecting to the learner.
    pub reconnect: BackoffConfig,
    /// Serve `Insert` without a token on an address beyond loopback (refused otherwise).
    pub allow_open: bool,
    /// What data that can be real looks like; beyond it a segment is refused (`out_of_bounds`).
    pub bounds: DataBounds,
    /// Largest forward jump of a stream's sequence number counted as loss; a larger one is
    /// refused (`seq_jump`) without changing the stream.
    pub max_seq_gap: u64,
    /// Most (actor, environment) streams tracked; beyond it the least recent is forgotten.
    pub max_streams: usize,
    /// Most segments of unannounced versions the ingest holds back; beyond it the oldest is
    /// inserted at once (and refused as `future_version` if its version is still unannounced).
    pub max_held_segments: usize,
    /// What one sampling call, and one client, may take (`[sampling]`).
    pub sampling: SamplingLimits,
}

/// Bounds on `SampleWindows` and `SampleTransitions`: the answer is drawn and copied under the
/// table's lock (encoded and sent after it is released), so its size bounds how long ingest
/// and `GetBatch` wait; a call holds its answer until the client has read it, so the calls in
/// flight (counted until then) bound the memory they pin: at most `max_calls` answers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SamplingLimits {
    /// Largest answer of one call, bytes of floats (the model trainer's default batches take
    /// well under 1 MiB). A larger request is refused INVALID_ARGUMENT, naming the limit.
    pub max_answer_bytes: u64,
    /// Sampling calls in flight, all clients together; one more is refused RESOURCE_EXHAUSTED.
    pub max_calls: usize,
    /// Sampling calls in flight from one client address.
    pub max_calls_per_client: usize,
}

impl Default for SamplingLimits {
    fn default() -> Self {
        SamplingLimits {
            max_answer_bytes: 32 << 20,
            max_calls: 8,
            max_calls_per_client: 4,
        }
    }
}

impl Default for ServiceConfig {
    fn default() -> Self {
        ServiceConfig {
            listen: SocketAddr::from(([127, 0, 0, 1], 50052)),
            run: "mscv".into(),
            shm_prefix: None,
            env: EnvId::Hopper,
            capacity_steps: ReplayConfig::new(1, 1).capacity_steps,
            max_staleness: ReplayConfig::new(1, 1).max_staleness,
            token: None,
            access: Default::default(),
            learner_addr: "127.0.0.1:50051".into(),
            rate_limiter: RateLimiterConfig::MinSize { min_size: 1000 },
            future_hold_ms: 15_000,
            stats_interval_secs: 10,
            reconnect: BackoffConfig::default(),
            allow_open: false,
            bounds: DataBounds::default(),
            max_seq_gap: ReplayConfig::new(1, 1).max_seq_gap,
            max_streams: ReplayConfig::new(1, 1).max_streams,
            max_held_segments: 16_384,
            sampling: SamplingLimits::default(),
        }
    }
}

impl ServiceConfig {
    /// The replay table's config: sizes from the task.
    pub fn replay_config(&self) -> ReplayConfig {
        ReplayConfig {
            capacity_steps: self.capacity_steps,
            max_staleness: self.max_staleness,
            bounds: self.bounds,
            max_seq_gap: self.max_seq_gap,
            max_streams: self.max_streams,
            ..ReplayConfig::new(self.env.obs_dim(), self.env.act_dim())
        }
    }

    /// The segment channel's config: the run and prefix, every other setting at the default
    /// that actors use too (peers must agree on them).
    pub fn channel_config(&self) -> ChannelConfig {
        ChannelConfig::with_prefix(self.run.clone(), self.shm_prefix.clone())
    }

    pub fn future_hold(&self) -> Duration {
        Duration::from_millis(self.future_hold_ms)
    }

    /// Checks every field once, at start, through the constructors that will use them.
    pub fn validate(&self) -> Result<(), ServiceError> {
        self.replay_config().validate()?;
        self.channel_config().validate()?;
        RateLimiter::new(self.rate_limiter)?;
        let auth = self.auth()?;
        mscv_proto::server::check_exposure(self.listen.ip(), auth.is_enabled(), self.allow_open)
            .map_err(|why| ServiceError::config("listen", why))?;
        if !self.learner_addr.is_empty() {
            check_addr("learner_addr", &self.learner_addr)?;
        }
        if self.stats_interval_secs == 0 {
            return Err(ServiceError::config(
                "stats_interval_secs",
                "must be positive",
            ));
        }
        self.reconnect
            .validate()
            .map_err(|why| ServiceError::config("reconnect", why))?;
        if self.max_held_segments == 0 {
            return Err(ServiceError::config(
                "max_held_segments",
                "must be positive",
            ));
        }
        let s = &self.sampling;
        for (field, v) in [
            ("sampling.max_answer_bytes", s.max_answer_bytes),
            ("sampling.max_calls", s.max_calls as u64),
            (
                "sampling.max_calls_per_client",
                s.max_calls_per_client as u64,
            ),
        ] {
            if v == 0 {
                return Err(ServiceError::config(field, "must be positive"));
            }
        }
        if s.max_answer_bytes > mscv_proto::MAX_MESSAGE_BYTES as u64 {
            return Err(ServiceError::config(
                "sampling.max_answer_bytes",
                format!(
                    "at most {} (the largest message a client decodes)",
                    mscv_proto::MAX_MESSAGE_BYTES
                ),
            ));
        }
        Ok(())
    }

    /// The credentials the files name, read and checked.
    pub fn credentials(&self) -> Result<mscv_proto::server::Credentials, ServiceError> {
        Ok(self.access.load(self.token.as_deref())?)
    }

    /// Who may call what: replay serves the actors (Insert), the learner (GetBatch, sampling)
    /// and the model trainer (sampling).
    pub fn auth(&self) -> Result<mscv_proto::Auth, ServiceError> {
        use mscv_proto::server::Role;
        Ok(self
            .credentials()?
            .server_auth(None, &[Role::Actor, Role::Learner, Role::Trainer])?)
    }

    /// A copy fit for the log: the token replaced.
    pub fn redacted(&self) -> Self {
        Self {
            token: mscv_runtime::config_file::redacted(&self.token),
            ..self.clone()
        }
    }
}

fn check_addr(field: &'static str, addr: &str) -> Result<(), ServiceError> {
    mscv_proto::client::check_address(addr).map_err(|e| ServiceError::config(field, e.to_string()))
}

/// The command line. Every flag overrides the file's value.
#[derive(Debug, Clone, Default, clap::Parser)]
#[command(name = "replay", about = "MSCV replay service", version)]
pub struct ServiceArgs {
    /// TOML file with `ServiceConfig` fields; flags override it.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Listen address, e.g. 127.0.0.1:50052.
    #[arg(long)]
    pub listen: Option<SocketAddr>,
    /// Serve on the listening socket inherited as this file descriptor instead of binding
    /// `listen` (how `learner --actors N` starts its children: it binds their ports, so a
    /// restarted child keeps its port and callers wait in the socket's backlog meanwhile).
    #[arg(long, value_name = "FD")]
    pub listen_fd: Option<i32>,
    /// Run name (the shared-memory service is mscv/<run>/segments).
    #[arg(long)]
    pub run: Option<String>,
    /// Prefix of iceoryx2's files.
    #[arg(long)]
    pub shm_prefix: Option<String>,
    /// Task id, e.g. Hopper-v5; fixes the observation and action sizes.
    #[arg(long)]
    pub env: Option<EnvId>,
    #[arg(long)]
    pub capacity_steps: Option<usize>,
    #[arg(long)]
    pub max_staleness: Option<u64>,
    /// One token for every role (earlier versions' setup; `ps` shows it: prefer the files
    /// below).
    #[arg(long, env = "MSCV_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
    #[command(flatten)]
    pub access: mscv_proto::server::AccessArgs,
    /// Serve Insert without a token on an address beyond loopback (`allow_open`); without it
    /// such a config is refused.
    #[arg(long)]
    pub allow_open: bool,
    /// The learner's PolicyService address; "" watches nothing.
    #[arg(long)]
    pub learner_addr: Option<String>,
    /// Steps replay must hold before windows or transitions are sampled (a min-size rate
    /// limiter; a ratio limiter is set in the file).
    #[arg(long)]
    pub sample_min_size: Option<u64>,
    /// How long a segment of a version not announced yet waits before it is refused, ms
    /// (default 15000).
    #[arg(long)]
    pub future_hold_ms: Option<u64>,
    #[arg(long)]
    pub stats_interval_secs: Option<u64>,
    #[command(flatten)]
    pub log: mscv_runtime::logging::LogArgs,
    #[command(flatten)]
    pub metrics: mscv_runtime::telemetry::MetricsArgs,
}

impl ServiceArgs {
    /// The file (or the defaults), then the flags, validated.
    pub fn resolve(&self) -> Result<ServiceConfig, ServiceError> {
        let mut c: ServiceConfig =
            mscv_runtime::config_file::file_or_default(self.config.as_deref())?;
        mscv_runtime::apply_flags!(c, self;
            listen => listen,
            run => run,
            env => env,
            capacity_steps => capacity_steps,
            max_staleness => max_staleness,
            learner_addr => learner_addr,
            future_hold_ms => future_hold_ms,
            stats_interval_secs => stats_interval_secs,
            shm_prefix => shm_prefix,
            token => token,
        );
        self.access.apply(&mut c.access);
        c.allow_open |= self.allow_open;
        if let Some(min_size) = self.sample_min_size {
            c.rate_limiter = RateLimiterConfig::MinSize { min_size };
        }
        c.validate()?;
        Ok(c)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[test]
    fn defaults_validate_and_follow_the_topology() {
        let c = ServiceConfig::default();
        c.validate().unwrap();
        assert_eq!(c.listen.to_string(), "127.0.0.1:50052");
        assert_eq!(c.learner_addr, "127.0.0.1:50051");
        assert_eq!(
            (c.replay_config().obs_dim, c.replay_config().act_dim),
            (11, 3)
        );
    }

    #[test]
    fn toml_with_an_unknown_key_is_refused() {
        let bad: Result<ServiceConfig, _> = toml::from_str("capacity = 10\n");
        assert!(bad.is_err());
        let good: ServiceConfig = toml::from_str(
            "env = \"Walker2d-v5\"\ncapacity_steps = 10\n\
             [rate_limiter.min_size]\nmin_size = 5\n",
        )
        .unwrap();
        assert_eq!(good.replay_config().obs_dim, 17);
        assert_eq!(
            good.rate_limiter,
            RateLimiterConfig::MinSize { min_size: 5 }
        );
    }

    #[test]
    fn flags_override_the_defaults_and_bad_values_are_refused() {
        let args = ServiceArgs::parse_from([
            "replay",
            "--run",
            "r1",
            "--sample-min-size",
            "7",
            "--learner-addr",
            "",
        ]);
        let c = args.resolve().unwrap();
        assert_eq!(c.run, "r1");
        assert_eq!(c.rate_limiter, RateLimiterConfig::MinSize { min_size: 7 });
        assert!(c.learner_addr.is_empty());
        for bad in [
            vec!["replay", "--run", "a/b"],
            vec!["replay", "--capacity-steps", "0"],
            vec!["replay", "--sample-min-size", "0"],
            vec!["replay", "--token", "has space"],
        ] {
            assert!(
                ServiceArgs::parse_from(bad.clone()).resolve().is_err(),
                "{bad:?}"
            );
        }
    }

    #[test]
    fn the_logged_config_hides_the_token() {
        let c = ServiceConfig {
            token: Some("s3cret".into()),
            ..Default::default()
        };
        assert!(!format!("{:?}", c.redacted()).contains("s3cret"));
    }
}
