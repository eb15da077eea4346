//! The local cluster's credentials: one per role and one per local actor, each child given
//! only the files it needs.
//!
//! `learner --actors N` needs no token from its user: it makes a fresh one per role in
//! `<run>/cluster/secrets/` (a folder only its owner can open, files only its owner can
//! read) and keeps them for the run directory's life, so that a resumed run's children and
//! remote actors keep working. Servers get digests, not tokens (`sha256:...`): replay can
//! check the learner's token without being able to present it.
//!
//! | file | holds | given to |
//! |---|---|---|
//! | `learner.token` | the learner's token (unless the user gave one) | the learner |
//! | `trainer.token` | the model trainer's token | the model trainer |
//! | `actor-<i>.token` | local actor i's token, for actor id i only | actor i |
//! | `remote-actors.token` | a token for actor ids N and up | remote actors, by hand |
//! | `learner.sha256`, `trainer.sha256` | the digests | replay; the model trainer (learner's) |
//! | `actors.tokens` | `IDS sha256:...` per actor token, the user's remote lines after | replay |

use std::io::Write;
use std::path::{Path, PathBuf};

use mscv_learner::config::TrainConfig;
use mscv_proto::server::{AccessConfig, Credential};
use tracing::info;

use crate::error::Error;

/// The files of one run's credentials.
#[derive(Debug, Clone)]
pub struct Secrets {
    pub dir: PathBuf,
    pub trainer_token: PathBuf,
    pub learner_digest: PathBuf,
    pub trainer_digest: PathBuf,
    pub actor_tokens: PathBuf,
    pub remote_actor_token: PathBuf,
    /// The user's read token file, handed to every child as it is.
    pub read_token: Option<PathBuf>,
    actors: Vec<PathBuf>,
}

impl Secrets {
    /// Local actor `i`'s token file.
    pub fn actor_token(&self, i: usize) -> &Path {
        &self.actors[i]
    }

    /// Replay's `[access]`: whom it accepts.
    pub fn replay_access(&self) -> AccessConfig {
        AccessConfig {
            learner_token_file: Some(self.learner_digest.clone()),
            trainer_token_file: Some(self.trainer_digest.clone()),
            actor_tokens_file: Some(self.actor_tokens.clone()),
            read_token_file: self.read_token.clone(),
            ..AccessConfig::default()
        }
    }

    /// The model trainer's `[access]`: its own token, and the learner's digest (RollBack).
    pub fn model_trainer_access(&self) -> AccessConfig {
        AccessConfig {
            token_file: Some(self.trainer_token.clone()),
            learner_token_file: Some(self.learner_digest.clone()),
            read_token_file: self.read_token.clone(),
            ..AccessConfig::default()
        }
    }

    /// Actor `i`'s `[access]`: its own token.
    pub fn actor_access(&self, i: usize) -> AccessConfig {
        AccessConfig {
            token_file: Some(self.actor_token(i).to_path_buf()),
            read_token_file: self.read_token.clone(),
            ..AccessConfig::default()
        }
    }
}

/// A file only its owner can read, written whole (a temporary file renamed into place).
fn write_private(path: &Path, text: &str) -> Result<(), Error> {
    use std::os::unix::fs::OpenOptionsExt;
    let tmp = path.with_extension("tmp");
    let _ = std::fs::remove_file(&tmp);
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .mode(0o600)
        .open(&tmp)
        .map_err(Error::io(&tmp))?;
    f.write_all(text.as_bytes())
        .and_then(|()| f.sync_all())
        .map_err(Error::io(&tmp))?;
    std::fs::rename(&tmp, path).map_err(Error::io(path))?;
    Ok(())
}

/// The token in `path`, made afresh when the file does not exist yet.
fn token_at(path: &Path) -> Result<String, Error> {
    if path.exists() {
        return mscv_proto::server::read_secret_file("secrets", path)
            .map_err(|e| Error::Internal(e.to_string()));
    }
    let token = mscv_proto::server::new_token();
    write_private(path, &format!("{token}\n"))?;
    Ok(token)
}

fn digest(token: &str) -> Result<String, Error> {
    Credential::of_token(token)
        .map(|c| c.digest_text())
        .map_err(|e| Error::Internal(e.to_string()))
}

/// Makes (or finds) the run's credentials and points the learner's own at its file when the
/// user gave none.
pub fn prepare(cfg: &mut TrainConfig) -> Result<Secrets, Error> {
    use std::os::unix::fs::PermissionsExt;
    let dir = cfg.run_dir().join("cluster").join("secrets");
    std::fs::create_dir_all(&dir).map_err(Error::io(&dir))?;
    std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o700))
        .map_err(Error::io(&dir))?;

    let learner_token = match cfg
        .cluster
        .credentials()
        .map_err(|e| Error::Internal(e.to_string()))?
        .own()
    {
        Some(t) => t.to_string(),
        None => {
            let path = dir.join("learner.token");
            let token = token_at(&path)?;
            cfg.cluster.access.token_file = Some(path);
            token
        }
    };
    let learner_digest = dir.join("learner.sha256");
    write_private(&learner_digest, &format!("{}\n", digest(&learner_token)?))?;

    let trainer_token = dir.join("trainer.token");
    let trainer_digest = dir.join("trainer.sha256");
    write_private(
        &trainer_digest,
        &format!("{}\n", digest(&token_at(&trainer_token)?)?),
    )?;

    let n = cfg.cluster.actors;
    let mut lines = String::from("# actor ids  token digest (made by learner --actors)\n");
    let mut actors = Vec::with_capacity(n);
    for i in 0..n {
        let path = dir.join(format!("actor-{i}.token"));
        lines.push_str(&format!("{i} {}\n", digest(&token_at(&path)?)?));
        actors.push(path);
    }
    let remote_actor_token = dir.join("remote-actors.token");
    lines.push_str(&format!(
        "{n}-{} {}\n",
        u32::MAX,
        digest(&token_at(&remote_actor_token)?)?
    ));
    if let Some(user) = &cfg.cluster.access.actor_tokens_file {
        let text = mscv_proto::server::read_secret_file("cluster.access.actor_tokens_file", user)
            .map_err(|e| Error::Internal(e.to_string()))?;
        mscv_proto::server::parse_actor_tokens(&text).map_err(|e| {
            Error::Internal(format!(
                "cluster.access.actor_tokens_file {}: {e}",
                user.display()
            ))
        })?;
        lines.push_str(&format!("# from {}\n{text}\n", user.display()));
    }
    let actor_tokens = dir.join("actors.tokens");
    write_private(&actor_tokens, &lines)?;
    info!(
        dir = %dir.display(),
        remote_actors = %remote_actor_token.display(),
        "credentials per role; remote actors use the remote-actors token with --actor-id {n} or more",
    );
    Ok(Secrets {
        dir,
        trainer_token,
        learner_digest,
        trainer_digest,
        actor_tokens,
        remote_actor_token,
        read_token: cfg.cluster.access.read_token_file.clone(),
        actors,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use mscv_proto::server::Role;

    #[test]
    fn each_child_gets_only_its_own_files_and_a_second_start_keeps_them() {
        let dir = tempfile::tempdir().unwrap();
        let mut cfg = TrainConfig {
            run_dir: Some(dir.path().join("run")),
            ..TrainConfig::default()
        };
        cfg.cluster.actors = 2;
        let s = prepare(&mut cfg).unwrap();
        let learner = cfg.cluster.credentials().unwrap();
        let own = learner.own().unwrap().to_string();

        // replay knows digests only, and scopes each actor token to its id
        let replay = s.replay_access();
        assert!(replay.token_file.is_none());
        let text = std::fs::read_to_string(replay.learner_token_file.as_ref().unwrap()).unwrap();
        assert!(text.starts_with("sha256:") && !text.contains(&own));
        let auth = replay
            .load(None)
            .unwrap()
            .server_auth(None, &[Role::Actor, Role::Learner, Role::Trainer])
            .unwrap();
        let bearer = |t: &str| format!("Bearer {t}");
        let a0 = std::fs::read_to_string(s.actor_token(0)).unwrap();
        let caller = auth
            .check_authorization(
                "/mscv.v1.ReplayService/Insert",
                Some(bearer(a0.trim()).as_bytes()),
            )
            .unwrap();
        assert!(caller.may_act_as(0) && !caller.may_act_as(1));
        assert!(
            auth.check_authorization(
                "/mscv.v1.ReplayService/GetBatch",
                Some(bearer(a0.trim()).as_bytes())
            )
            .is_err()
        );
        assert!(
            auth.check_authorization(
                "/mscv.v1.ReplayService/GetBatch",
                Some(bearer(&own).as_bytes())
            )
            .is_ok()
        );
        let remote = std::fs::read_to_string(&s.remote_actor_token).unwrap();
        let caller = auth
            .check_authorization(
                "/mscv.v1.ReplayService/Insert",
                Some(bearer(remote.trim()).as_bytes()),
            )
            .unwrap();
        assert!(!caller.may_act_as(1) && caller.may_act_as(2) && caller.may_act_as(u32::MAX));

        // only the owner can open the folder and read the files
        use std::os::unix::fs::PermissionsExt;
        let mode = |p: &Path| std::fs::metadata(p).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode(&s.dir), 0o700);
        assert_eq!(mode(s.actor_token(1)), 0o600);

        // a resumed run finds the same tokens
        let mut again = TrainConfig {
            run_dir: Some(dir.path().join("run")),
            ..TrainConfig::default()
        };
        again.cluster.actors = 2;
        let s2 = prepare(&mut again).unwrap();
        assert_eq!(
            again.cluster.credentials().unwrap().own(),
            Some(own.as_str())
        );
        assert_eq!(
            std::fs::read_to_string(s2.actor_token(0)).unwrap(),
            std::fs::read_to_string(s.actor_token(0)).unwrap()
        );
    }
}
