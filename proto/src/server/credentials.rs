//! Where credentials come from: files (recommended: a token on a command line shows in `ps`),
//! the environment, or a config file; and what each process makes of them: the [`Auth`] its
//! server checks callers with, and the [`BearerToken`]s its clients present.
//!
//! Every process takes the same keys ([`AccessConfig`] in its TOML, [`AccessArgs`] as flags
//! and environment variables):
//! - `token_file` (`--token-file`, `MSCV_TOKEN_FILE`): this process's own credential, presented
//!   on its calls (the learner's is the learner role's, the model trainer's the trainer's, an
//!   actor's an actor token); `--token` / `MSCV_TOKEN` give it inline;
//! - `learner_token_file`, `trainer_token_file`, `actor_tokens_file`: what a server accepts
//!   from each role: a token, or its digest `sha256:<hex>` so the server can check a token it
//!   does not hold; an actor tokens file has one `IDS TOKEN` line per actor token;
//! - `read_token_file`: closes the reads of a server to anyone without a credential it knows,
//!   and is what a client presents on its reads.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use tracing::warn;

use super::auth::{ActorIds, Auth, Credential, Role};
use crate::client::BearerToken;
use crate::error::Error;

/// Largest credential file read: a token is tens of bytes, an actor tokens file a line per
/// actor token.
const MAX_FILE_BYTES: u64 = 1 << 20;

/// The credential files of one process, as its config file names them (`[access]`).
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AccessConfig {
    /// A file holding this process's own token: what it presents on its calls, and for the
    /// learner and the model trainer, what their own state-changing rpcs accept from their role.
    pub token_file: Option<PathBuf>,
    /// A file holding the learner's token or its `sha256:` digest: replay (GetBatch, sampling)
    /// and the model trainer (RollBack) accept it.
    pub learner_token_file: Option<PathBuf>,
    /// The model trainer's token or digest: replay accepts it for sampling; the model trainer
    /// for PublishModel (its own token is used when this is absent).
    pub trainer_token_file: Option<PathBuf>,
    /// Replay: one line per actor token, `IDS TOKEN` (IDS `7`, `0-7` or `*`; TOKEN the token
    /// or its `sha256:` digest; `#` starts a comment): the actor ids each may insert under.
    pub actor_tokens_file: Option<PathBuf>,
    /// A read token: a server that has one answers reads (Act, snapshots, Status, Stats) only
    /// to a caller with a credential it knows; a client presents it on its reads.
    pub read_token_file: Option<PathBuf>,
}

/// [`AccessConfig`] as flags and environment variables; a flag replaces the file's key.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct AccessArgs {
    /// A file holding this process's own token (its credential on calls to others; the
    /// learner's and model trainer's also guard their own rpcs). Preferred to --token, which
    /// `ps` shows.
    #[arg(long, env = "MSCV_TOKEN_FILE", value_name = "FILE")]
    pub token_file: Option<PathBuf>,
    /// Servers: a file with the learner's token or its sha256: digest (replay: GetBatch and
    /// sampling; model trainer: RollBack).
    #[arg(long, env = "MSCV_LEARNER_TOKEN_FILE", value_name = "FILE")]
    pub learner_token_file: Option<PathBuf>,
    /// Servers: a file with the model trainer's token or digest (replay: sampling; model
    /// trainer: PublishModel).
    #[arg(long, env = "MSCV_TRAINER_TOKEN_FILE", value_name = "FILE")]
    pub trainer_token_file: Option<PathBuf>,
    /// Replay: a file of `IDS TOKEN` lines, the actor tokens and the actor ids each may insert
    /// under (IDS `7`, `0-7` or `*`; TOKEN may be a sha256: digest).
    #[arg(long, env = "MSCV_ACTOR_TOKENS_FILE", value_name = "FILE")]
    pub actor_tokens_file: Option<PathBuf>,
    /// A file with the read token: a server answers reads only to callers it knows; a client
    /// presents it on reads.
    #[arg(long, env = "MSCV_READ_TOKEN_FILE", value_name = "FILE")]
    pub read_token_file: Option<PathBuf>,
}

impl AccessArgs {
    /// The flags given replace `config`'s keys.
    pub fn apply(&self, config: &mut AccessConfig) {
        let pairs = [
            (&self.token_file, &mut config.token_file),
            (&self.learner_token_file, &mut config.learner_token_file),
            (&self.trainer_token_file, &mut config.trainer_token_file),
            (&self.actor_tokens_file, &mut config.actor_tokens_file),
            (&self.read_token_file, &mut config.read_token_file),
        ];
        for (flag, key) in pairs {
            if let Some(v) = flag {
                *key = Some(v.clone());
            }
        }
    }
}

fn bad(name: &'static str, reason: String) -> Error {
    Error::BadSetting { name, reason }
}

/// The contents of a credential file: read whole (bounded), surrounding whitespace dropped.
pub fn read_secret_file(name: &'static str, path: &Path) -> Result<String, Error> {
    use std::io::Read;
    let file = std::fs::File::open(path)
        .map_err(|e| bad(name, format!("cannot read {}: {e}", path.display())))?;
    let mut text = String::new();
    file.take(MAX_FILE_BYTES + 1)
        .read_to_string(&mut text)
        .map_err(|e| bad(name, format!("cannot read {}: {e}", path.display())))?;
    if text.len() as u64 > MAX_FILE_BYTES {
        return Err(bad(
            name,
            format!("{} is over {MAX_FILE_BYTES} bytes", path.display()),
        ));
    }
    let text = text.trim();
    if text.is_empty() {
        return Err(bad(name, format!("{} is empty", path.display())));
    }
    Ok(text.to_string())
}

fn credential_file(name: &'static str, path: &Path) -> Result<Credential, Error> {
    let text = read_secret_file(name, path)?;
    Credential::parse(&text).map_err(|e| bad(name, format!("{}: {e}", path.display())))
}

/// A fresh token: 32 random bytes from the operating system, as 64 hex digits.
pub fn new_token() -> String {
    use ring::rand::SecureRandom;
    let mut bytes = [0u8; 32];
    ring::rand::SystemRandom::new()
        .fill(&mut bytes)
        .expect("the operating system's random source works");
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// An actor tokens file: `IDS TOKEN` per line, `#` comments, blank lines ignored.
pub fn parse_actor_tokens(text: &str) -> Result<Vec<(ActorIds, Credential)>, String> {
    let mut out = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let line = line.split('#').next().unwrap_or("").trim();
        if line.is_empty() {
            continue;
        }
        let mut parts = line.split_whitespace();
        let (Some(ids), Some(token), None) = (parts.next(), parts.next(), parts.next()) else {
            return Err(format!(
                "line {}: expected `IDS TOKEN` (e.g. `0-7 sha256:...`)",
                n + 1
            ));
        };
        let ids: ActorIds = ids.parse().map_err(|e| format!("line {}: {e}", n + 1))?;
        let credential = Credential::parse(token).map_err(|e| format!("line {}: {e}", n + 1))?;
        out.push((ids, credential));
    }
    if out.is_empty() {
        return Err("no `IDS TOKEN` line".into());
    }
    Ok(out)
}

/// One process's credentials, loaded and checked.
#[derive(Clone, Default)]
pub struct Credentials {
    own: Option<String>,
    read: Option<String>,
    learner: Option<Credential>,
    trainer: Option<Credential>,
    actors: Vec<(ActorIds, Credential)>,
}

impl std::fmt::Debug for Credentials {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Credentials")
            .field("own", &self.own.as_ref().map(|_| "<redacted>"))
            .field("read", &self.read.as_ref().map(|_| "<redacted>"))
            .field("learner", &self.learner.is_some())
            .field("trainer", &self.trainer.is_some())
            .field("actors", &self.actors.len())
            .finish()
    }
}

impl AccessConfig {
    /// Whether any credential file is named.
    pub fn is_empty(&self) -> bool {
        self == &AccessConfig::default()
    }

    /// Reads every named file; `inline` is the process's own token given inline (`--token`,
    /// `MSCV_TOKEN`, or the config's `token`), refused together with `token_file`.
    pub fn load(&self, inline: Option<&str>) -> Result<Credentials, Error> {
        let own = match (&self.token_file, inline) {
            (Some(_), Some(_)) => {
                return Err(bad(
                    "token_file",
                    "both a token file and an inline token (--token / MSCV_TOKEN) are given: \
                     keep the file"
                        .into(),
                ));
            }
            (Some(path), None) => Some(read_secret_file("token_file", path)?),
            (None, Some(t)) => Some(t.to_string()),
            (None, None) => None,
        };
        if let Some(t) = &own {
            super::auth::validate_token(t)
                .map_err(|e| bad("token_file", format!("the token: {e}")))?;
        }
        let read = match &self.read_token_file {
            Some(path) => {
                let t = read_secret_file("read_token_file", path)?;
                if t.starts_with(super::auth::DIGEST_PREFIX) {
                    return Err(bad(
                        "read_token_file",
                        format!(
                            "{} holds a digest: the read token itself is needed, since every \
                             process that checks it also presents it",
                            path.display()
                        ),
                    ));
                }
                super::auth::validate_token(&t)
                    .map_err(|e| bad("read_token_file", format!("{}: {e}", path.display())))?;
                Some(t)
            }
            None => None,
        };
        let learner = self
            .learner_token_file
            .as_deref()
            .map(|p| credential_file("learner_token_file", p))
            .transpose()?;
        let trainer = self
            .trainer_token_file
            .as_deref()
            .map(|p| credential_file("trainer_token_file", p))
            .transpose()?;
        let actors = match &self.actor_tokens_file {
            Some(path) => {
                let text = read_secret_file("actor_tokens_file", path)?;
                parse_actor_tokens(&text)
                    .map_err(|e| bad("actor_tokens_file", format!("{}: {e}", path.display())))?
            }
            None => Vec::new(),
        };
        Ok(Credentials {
            own,
            read,
            learner,
            trainer,
            actors,
        })
    }
}

impl Credentials {
    /// This process's own token, if any.
    pub fn own(&self) -> Option<&str> {
        self.own.as_deref()
    }

    /// Whether this process has any credential or checks any.
    pub fn is_empty(&self) -> bool {
        self.own.is_none()
            && self.read.is_none()
            && self.learner.is_none()
            && self.trainer.is_none()
            && self.actors.is_empty()
    }

    /// What this process presents on calls that need its role.
    pub fn bearer(&self) -> BearerToken {
        BearerToken::new(self.own.as_deref()).expect("validated when loaded")
    }

    /// What this process presents on reads of a server that may not know its role (the
    /// learner's PolicyService, for actors, replay and the model trainer): the read token when
    /// one is configured, else its own.
    pub fn read_bearer(&self) -> BearerToken {
        BearerToken::new(self.read.as_deref().or(self.own.as_deref())).expect("validated")
    }

    /// The [`Auth`] of a server whose own token is of `own_role` (the learner's, the model
    /// trainer's; `None` for replay) and whose rpcs need the roles `serves`.
    ///
    /// - nothing configured: open ([`super::check_exposure`] keeps that to loopback);
    /// - only the process's own token (and perhaps a read token): that one token for every
    ///   role, as in earlier versions, with a warning;
    /// - any role's file: access by role, and every role in `serves` must then have a
    ///   credential (an error names the flag that gives it).
    pub fn server_auth(&self, own_role: Option<Role>, serves: &[Role]) -> Result<Auth, Error> {
        let role_files =
            self.learner.is_some() || self.trainer.is_some() || !self.actors.is_empty();
        let read = self.read.as_deref().map(Credential::of_token).transpose()?;
        if !role_files {
            let mut auth = match &self.own {
                None => Auth::roles(),
                Some(t) => {
                    warn!(
                        "one token for every role: whoever holds it may also insert, take \
                         batches, publish and roll back; give each role its own \
                         (--learner-token-file, --trainer-token-file, --actor-tokens-file)"
                    );
                    Auth::with_token(t)?
                }
            };
            if let Some(r) = read {
                auth = auth.grant(Role::Reader, r);
            }
            return Ok(auth);
        }
        let mut auth = Auth::roles();
        if let (Some(role), Some(t)) = (own_role, &self.own) {
            auth = auth.grant(role, Credential::of_token(t)?);
        }
        if let Some(c) = &self.learner {
            auth = auth.grant(Role::Learner, c.clone());
        }
        if let Some(c) = &self.trainer {
            auth = auth.grant(Role::Trainer, c.clone());
        }
        for (ids, c) in &self.actors {
            auth = auth.actor(*ids, c.clone());
        }
        if let Some(r) = read {
            auth = auth.grant(Role::Reader, r);
        }
        for role in serves {
            if !auth.has(*role) {
                return Err(bad(
                    "access",
                    format!(
                        "this server checks credentials by role but has none for the {role}: \
                         give {} (its rpcs would be refused to everyone)",
                        role.flag()
                    ),
                ));
            }
        }
        Ok(auth)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn actor_token_lines_parse_with_comments_and_errors_name_the_line() {
        let text = "# local actors\n0-1 tok-a\n\n100-199 sha256:".to_string() + &"ab".repeat(32);
        let got = parse_actor_tokens(&text).unwrap();
        assert_eq!(got.len(), 2);
        assert_eq!(got[0].0, "0-1".parse().unwrap());
        assert_eq!(got[0].1, Credential::of_token("tok-a").unwrap());
        for (bad, want) in [
            ("0-1", "line 1"),
            ("0-1 a b", "line 1"),
            ("x tok", "line 1"),
            ("# nothing", "no `IDS TOKEN`"),
            ("1 tok\n2-1 tok", "line 2"),
        ] {
            let e = parse_actor_tokens(bad).unwrap_err();
            assert!(e.contains(want), "{bad:?}: {e}");
        }
    }

    fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        p
    }

    #[test]
    fn files_load_into_a_server_auth_by_role_and_missing_roles_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let learner = write(dir.path(), "learner", "lrn\n");
        let digest = Credential::of_token("trn").unwrap().digest_text();
        let trainer = write(dir.path(), "trainer", &digest);
        let actors = write(dir.path(), "actors", "0-3 act\n");
        let cfg = AccessConfig {
            learner_token_file: Some(learner),
            trainer_token_file: Some(trainer),
            actor_tokens_file: Some(actors),
            ..AccessConfig::default()
        };
        let creds = cfg.load(None).unwrap();
        let auth = creds
            .server_auth(None, &[Role::Actor, Role::Learner, Role::Trainer])
            .unwrap();
        let ok = |path: &str, t: &str| {
            auth.check_authorization(path, Some(format!("Bearer {t}").as_bytes()))
                .is_ok()
        };
        assert!(ok("/mscv.v1.ReplayService/GetBatch", "lrn"));
        assert!(ok("/mscv.v1.ReplayService/SampleWindows", "trn"));
        assert!(ok("/mscv.v1.ReplayService/Insert", "act"));
        assert!(!ok("/mscv.v1.ReplayService/GetBatch", "act"));

        let only_learner = AccessConfig {
            learner_token_file: cfg.learner_token_file.clone(),
            ..AccessConfig::default()
        };
        let e = only_learner
            .load(None)
            .unwrap()
            .server_auth(None, &[Role::Actor, Role::Learner, Role::Trainer])
            .unwrap_err()
            .to_string();
        assert!(e.contains("--actor-tokens-file"), "{e}");
    }

    #[test]
    fn the_own_token_alone_is_the_single_token_and_both_forms_at_once_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let own = write(dir.path(), "own", "  s3cret \n");
        let cfg = AccessConfig {
            token_file: Some(own),
            ..AccessConfig::default()
        };
        let creds = cfg.load(None).unwrap();
        assert_eq!(creds.own(), Some("s3cret"));
        let auth = creds
            .server_auth(Some(Role::Learner), &[Role::Learner])
            .unwrap();
        assert!(auth.is_single_token());
        assert!(cfg.load(Some("other")).is_err());
        let empty = write(dir.path(), "empty", "\n");
        let e = AccessConfig {
            token_file: Some(empty),
            ..AccessConfig::default()
        }
        .load(None)
        .unwrap_err()
        .to_string();
        assert!(e.contains("empty"), "{e}");
        let e = AccessConfig {
            token_file: Some(dir.path().join("absent")),
            ..AccessConfig::default()
        }
        .load(None)
        .unwrap_err()
        .to_string();
        assert!(e.contains("absent") && e.contains("token_file"), "{e}");
        assert!(
            !AccessConfig::default()
                .load(None)
                .unwrap()
                .server_auth(None, &[])
                .unwrap()
                .is_enabled()
        );
    }

    #[test]
    fn the_learners_own_token_guards_its_role_beside_the_others() {
        let dir = tempfile::tempdir().unwrap();
        let cfg = AccessConfig {
            token_file: Some(write(dir.path(), "own", "trn")),
            learner_token_file: Some(write(dir.path(), "l", "lrn")),
            ..AccessConfig::default()
        };
        let auth = cfg
            .load(None)
            .unwrap()
            .server_auth(Some(Role::Trainer), &[Role::Trainer, Role::Learner])
            .unwrap();
        let ok = |path: &str, t: &str| {
            auth.check_authorization(path, Some(format!("Bearer {t}").as_bytes()))
                .is_ok()
        };
        assert!(ok("/mscv.v1.ModelService/PublishModel", "trn"));
        assert!(!ok("/mscv.v1.ModelService/PublishModel", "lrn"));
        assert!(ok("/mscv.v1.ModelService/RollBack", "lrn"));
        assert!(!ok("/mscv.v1.ModelService/RollBack", "trn"));
    }
}
