//! The actor process's configuration: one struct with defaults in code, loadable from TOML,
//! overridable by flags ([`ActorArgs`]), validated once by [`ActorConfig::validate`].

use std::path::PathBuf;
use std::time::Duration;

use mscv_envs::EnvId;
use mscv_proto::client::Compression;
use mscv_replay::shm::ChannelConfig;
use serde::{Deserialize, Serialize};

use crate::ActorError;
use crate::backoff::BackoffConfig;

/// How closed segments reach replay.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Transport {
    /// iceoryx2 shared memory to the replay service on this machine (run `run`).
    Shm,
    /// gRPC `Insert` to the replay service at `replay_addr`.
    Grpc,
}

/// Everything the actor process is told. Defaults are the distributed topology's: Hopper-v5,
/// the learner on 127.0.0.1:50051, shared memory of run `mscv`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ActorConfig {
    /// Written into every segment; actors of one run need distinct ids, or replay takes their
    /// segments for one stream.
    pub actor_id: u32,
    pub env: EnvId,
    /// Environments stepped in lockstep.
    pub num_envs: usize,
    /// Threads stepping them.
    pub threads: usize,
    /// Seeds the environments' resets and the policy noise (mixed with `actor_id`).
    pub seed: u64,
    /// Longest segment; shorter at episode ends and policy changes.
    pub segment_len: usize,
    /// The learner's `PolicyService`.
    pub learner_addr: String,
    pub transport: Transport,
    /// Run name (shm): the segment service is `mscv/<run>/segments`.
    pub run: String,
    /// Prefix of iceoryx2's files (shm); must match the replay service's.
    pub shm_prefix: Option<String>,
    /// The replay service (grpc).
    pub replay_addr: String,
    /// This actor's token inline (`Insert`; replay's actor tokens file says which actor ids it
    /// may insert under). `MSCV_TOKEN` on the command line; prefer `access.token_file`.
    pub token: Option<String>,
    /// Credential files (`[access]`): `token_file`, this actor's own token; `read_token_file`,
    /// presented on the learner's WatchPolicy when the learner closes its reads.
    pub access: mscv_proto::server::AccessConfig,
    /// Stop after this many environment steps, all environments together (rounded up to a
    /// multiple of `num_envs`); 0 runs until shutdown.
    pub max_steps: u64,
    /// Most environment steps with one policy version (rounded up to a multiple of
    /// `num_envs`): then the open segments are delivered and the actor waits for the next
    /// version instead of stepping on with a version whose batch is full. Set to the learner's
    /// `batch_steps`, one actor alone can fill a batch (so a dead neighbour never stalls the
    /// run) and N actors step at most N batches per iteration. An actor that has waited 10 s
    /// steps another share: the learner still waiting means those steps were lost (a
    /// restarted replay). 0: no limit.
    pub max_steps_per_version: u64,
    /// Segments waiting for gRPC delivery; when full, stepping waits.
    pub insert_buffer: usize,
    /// Most segments per `Insert` call.
    pub insert_batch: usize,
    /// How `Insert` calls are compressed (grpc): none, gzip or zstd. Segments are float data
    /// that shrink by 6-8 %, so only a link slower than the compressor gains from it.
    pub insert_compression: Compression,
    /// On shutdown, how long to keep trying to deliver the last segments to a replay that does
    /// not take them; what is left after it is reported as lost.
    pub drain_timeout_ms: u64,
    /// Seconds between progress lines.
    pub log_interval_secs: u64,
    /// Reconnecting to the learner and retrying deliveries to replay.
    pub reconnect: BackoffConfig,
}

impl Default for ActorConfig {
    fn default() -> Self {
        ActorConfig {
            actor_id: 0,
            env: EnvId::Hopper,
            num_envs: 8,
            threads: 2,
            seed: 0,
            segment_len: 500,
            learner_addr: "127.0.0.1:50051".into(),
            transport: Transport::Shm,
            run: "mscv".into(),
            shm_prefix: None,
            replay_addr: "127.0.0.1:50052".into(),
            token: None,
            access: Default::default(),
            max_steps: 0,
            max_steps_per_version: 0,
            insert_buffer: 256,
            insert_batch: 32,
            insert_compression: Compression::None,
            drain_timeout_ms: 10_000,
            log_interval_secs: 10,
            reconnect: BackoffConfig::default(),
        }
    }
}

impl ActorConfig {
    /// The segment channel's config: the run and prefix, every other setting at the default
    /// that the replay service uses too (peers must agree on them).
    pub fn channel_config(&self) -> ChannelConfig {
        ChannelConfig::with_prefix(self.run.clone(), self.shm_prefix.clone())
    }

    pub fn drain_timeout(&self) -> Duration {
        Duration::from_millis(self.drain_timeout_ms)
    }

    /// The credentials the config names, read and checked.
    pub fn credentials(&self) -> Result<mscv_proto::server::Credentials, ActorError> {
        Ok(self.access.load(self.token.as_deref())?)
    }

    /// A copy fit for the log: the token replaced.
    pub fn redacted(&self) -> Self {
        Self {
            token: mscv_runtime::config_file::redacted(&self.token),
            ..self.clone()
        }
    }

    /// Checks every field once, at start.
    pub fn validate(&self) -> Result<(), ActorError> {
        for (field, v) in [
            ("num_envs", self.num_envs),
            ("threads", self.threads),
            ("segment_len", self.segment_len),
            ("insert_buffer", self.insert_buffer),
            ("insert_batch", self.insert_batch),
        ] {
            if v == 0 {
                return Err(ActorError::config(field, "must be positive"));
            }
        }
        if self.segment_len > u32::MAX as usize {
            return Err(ActorError::config("segment_len", "must fit in u32"));
        }
        if self.log_interval_secs == 0 {
            return Err(ActorError::config("log_interval_secs", "must be positive"));
        }
        check_addr("learner_addr", &self.learner_addr)?;
        match self.transport {
            Transport::Shm => self.channel_config().validate()?,
            Transport::Grpc => check_addr("replay_addr", &self.replay_addr)?,
        }
        let a = &self.access;
        if a.learner_token_file.is_some()
            || a.trainer_token_file.is_some()
            || a.actor_tokens_file.is_some()
        {
            return Err(ActorError::config(
                "access",
                "an actor serves no rpc: only token_file and read_token_file apply",
            ));
        }
        self.credentials()?;
        self.reconnect
            .validate()
            .map_err(|why| ActorError::config("reconnect", why))?;
        Ok(())
    }
}

fn check_addr(field: &'static str, addr: &str) -> Result<(), ActorError> {
    mscv_proto::client::check_address(addr).map_err(|e| ActorError::config(field, e.to_string()))
}

/// The command line. Every flag overrides the file's value.
#[derive(Debug, Clone, Default, clap::Parser)]
#[command(
    name = "actor",
    about = "MSCV actor: steps environments with the learner's policy",
    version
)]
pub struct ActorArgs {
    /// TOML file with `ActorConfig` fields; flags override it.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    #[arg(long)]
    pub actor_id: Option<u32>,
    /// Task id, e.g. Hopper-v5.
    #[arg(long)]
    pub env: Option<EnvId>,
    #[arg(long)]
    pub num_envs: Option<usize>,
    #[arg(long)]
    pub threads: Option<usize>,
    #[arg(long)]
    pub seed: Option<u64>,
    #[arg(long)]
    pub segment_len: Option<usize>,
    /// The learner's PolicyService, host:port.
    #[arg(long)]
    pub learner_addr: Option<String>,
    /// shm (this machine's replay, by run name) or grpc (replay at --replay-addr).
    #[arg(long, value_enum)]
    pub transport: Option<Transport>,
    #[arg(long)]
    pub run: Option<String>,
    #[arg(long)]
    pub shm_prefix: Option<String>,
    #[arg(long)]
    pub replay_addr: Option<String>,
    /// This actor's token inline (`ps` shows it: prefer --token-file).
    #[arg(long, env = "MSCV_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
    /// A file holding this actor's token (Insert).
    #[arg(long, env = "MSCV_TOKEN_FILE", value_name = "FILE")]
    pub token_file: Option<PathBuf>,
    /// A file holding the read token, for a learner that closes its reads.
    #[arg(long, env = "MSCV_READ_TOKEN_FILE", value_name = "FILE")]
    pub read_token_file: Option<PathBuf>,
    /// Environment steps before exiting; 0 runs until SIGINT/SIGTERM.
    #[arg(long)]
    pub max_steps: Option<u64>,
    /// Most steps with one policy version before waiting for the next; 0: no limit.
    #[arg(long)]
    pub max_steps_per_version: Option<u64>,
    /// Compression of the `Insert` calls (grpc): none, gzip, zstd.
    #[arg(long, value_enum)]
    pub insert_compression: Option<Compression>,
    #[arg(long)]
    pub drain_timeout_ms: Option<u64>,
    #[arg(long)]
    pub log_interval_secs: Option<u64>,
    #[command(flatten)]
    pub log: mscv_runtime::logging::LogArgs,
    #[command(flatten)]
    pub metrics: mscv_runtime::telemetry::MetricsArgs,
}

impl ActorArgs {
    /// The file (or the defaults), then the flags, validated.
    pub fn resolve(&self) -> Result<ActorConfig, ActorError> {
        let mut c: ActorConfig =
            mscv_runtime::config_file::file_or_default(self.config.as_deref())?;
        mscv_runtime::apply_flags!(c, self;
            actor_id => actor_id,
            env => env,
            num_envs => num_envs,
            threads => threads,
            seed => seed,
            segment_len => segment_len,
            learner_addr => learner_addr,
            transport => transport,
            run => run,
            replay_addr => replay_addr,
            max_steps => max_steps,
            max_steps_per_version => max_steps_per_version,
            drain_timeout_ms => drain_timeout_ms,
            insert_compression => insert_compression,
            log_interval_secs => log_interval_secs,
            shm_prefix => shm_prefix,
            token => token,
        );
        if let Some(f) = &self.token_file {
            c.access.token_file = Some(f.clone());
        }
        if let Some(f) = &self.read_token_file {
            c.access.read_token_file = Some(f.clone());
        }
        c.validate().map(|()| c)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn resolve(argv: &[&str]) -> Result<ActorConfig, ActorError> {
        <ActorArgs as clap::Parser>::parse_from(argv).resolve()
    }

    #[test]
    fn the_defaults_are_valid_and_dial_the_loopback_learner() {
        let c = ActorConfig::default();
        c.validate().unwrap();
        assert_eq!(c.learner_addr, "127.0.0.1:50051");
        assert_eq!(c.env, EnvId::Hopper);
        assert_eq!(c.channel_config().service_name(), "mscv/mscv/segments");
    }

    #[test]
    fn toml_with_an_unknown_key_is_refused() {
        assert!(toml::from_str::<ActorConfig>("envs = 3\n").is_err());
        let c: ActorConfig =
            toml::from_str("transport = \"grpc\"\nnum_envs = 3\n[reconnect]\nmax_ms = 200\n")
                .unwrap();
        assert_eq!((c.transport, c.num_envs), (Transport::Grpc, 3));
        assert_eq!(c.reconnect.max_ms, 200);
    }

    #[test]
    fn flags_override_and_bad_values_are_refused() {
        let c = resolve(&[
            "actor",
            "--transport",
            "grpc",
            "--replay-addr",
            "10.0.0.2:50052",
            "--num-envs",
            "2",
            "--insert-compression",
            "zstd",
        ])
        .unwrap();
        assert_eq!(c.transport, Transport::Grpc);
        assert_eq!(c.insert_compression, Compression::Zstd);
        assert!(
            <ActorArgs as clap::Parser>::try_parse_from(["actor", "--insert-compression", "lz4"])
                .is_err()
        );
        assert_eq!((c.replay_addr.as_str(), c.num_envs), ("10.0.0.2:50052", 2));
        assert!(resolve(&["actor", "--num-envs", "0"]).is_err());
        assert!(resolve(&["actor", "--run", "a/b"]).is_err());
        assert!(resolve(&["actor", "--learner-addr", "no such:address"]).is_err());
        assert!(resolve(&["actor", "--token", ""]).is_err());
    }

    #[test]
    fn the_logged_config_hides_the_token() {
        let c = resolve(&["actor", "--token", "s3cret"]).unwrap();
        assert_eq!(c.token.as_deref(), Some("s3cret"));
        assert!(!format!("{:?}", c.redacted()).contains("s3cret"));
    }
}
