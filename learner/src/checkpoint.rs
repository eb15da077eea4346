//! Atomic checkpoints: a directory per saved iteration, made complete under a temporary name and
//! then renamed, and a `LATEST` file naming the newest complete one, itself replaced atomically.
//! A process killed at any moment leaves either the previous checkpoint or the new one, never a
//! half-written one; `--resume` reads `LATEST`.
//!
//! ```text
//! <run>/checkpoints/LATEST            "iter-000040"
//! <run>/checkpoints/iter-000040/      learner.safetensors, value.safetensors, model.safetensors,
//!                                     state.json
//! ```

use std::fs::File;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("checkpoint io on {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("no checkpoint in {0}")]
    None(PathBuf),
    #[error("corrupt checkpoint {path}: {message}")]
    Corrupt { path: PathBuf, message: String },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> CheckpointError + '_ {
    move |source| CheckpointError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Where the run stood: everything besides the networks that resuming needs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunState {
    /// Policy updates done; the policy in the checkpoint has this version.
    pub iteration: u64,
    pub env_steps: u64,
    pub episodes: u64,
    /// The seed the run was started with; a resumed run must use the same one.
    pub seed: u64,
    pub env: String,
    pub algo: String,
    /// Random streams as (seed, stream, word position) of ChaCha8, by name.
    pub rngs: Vec<(String, [u8; 32], u64, u128)>,
    /// The run's configuration, as TOML, for the record.
    pub config_toml: String,
}

pub struct Checkpoints {
    dir: PathBuf,
}

fn fsync_dir(path: &Path) -> Result<(), CheckpointError> {
    File::open(path)
        .and_then(|f| f.sync_all())
        .map_err(io(path))
}

impl Checkpoints {
    pub fn new(run_dir: &Path) -> Self {
        Checkpoints {
            dir: run_dir.join("checkpoints"),
        }
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Writes a complete checkpoint for `state.iteration` and points `LATEST` at it.
    pub fn save(
        &self,
        state: &RunState,
        files: &[(&str, Vec<u8>)],
    ) -> Result<PathBuf, CheckpointError> {
        std::fs::create_dir_all(&self.dir).map_err(io(&self.dir))?;
        let name = format!("iter-{:06}", state.iteration);
        let tmp = self.dir.join(format!(".{name}.tmp{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&tmp);
        std::fs::create_dir_all(&tmp).map_err(io(&tmp))?;
        let json = serde_json::to_vec_pretty(state).map_err(|e| CheckpointError::Corrupt {
            path: tmp.clone(),
            message: e.to_string(),
        })?;
        for (file, bytes) in files
            .iter()
            .map(|(f, b)| (*f, b.as_slice()))
            .chain([("state.json", json.as_slice())])
        {
            let p = tmp.join(file);
            let mut f = File::create(&p).map_err(io(&p))?;
            std::io::Write::write_all(&mut f, bytes).map_err(io(&p))?;
            f.sync_all().map_err(io(&p))?;
        }
        fsync_dir(&tmp)?;
        let dest = self.dir.join(&name);
        if dest.exists() {
            std::fs::remove_dir_all(&dest).map_err(io(&dest))?;
        }
        std::fs::rename(&tmp, &dest).map_err(io(&dest))?;
        fsync_dir(&self.dir)?;
        mscv_metrics::write_atomic(&self.dir.join("LATEST"), name.as_bytes()).map_err(|e| {
            CheckpointError::Corrupt {
                path: self.dir.join("LATEST"),
                message: e.to_string(),
            }
        })?;
        self.prune(3);
        Ok(dest)
    }

    /// Keeps the newest `keep` checkpoints.
    fn prune(&self, keep: usize) {
        let Ok(rd) = std::fs::read_dir(&self.dir) else {
            return;
        };
        let mut names: Vec<String> = rd
            .filter_map(|e| e.ok())
            .filter_map(|e| e.file_name().into_string().ok())
            .filter(|n| n.starts_with("iter-"))
            .collect();
        names.sort();
        let n = names.len();
        for old in names.into_iter().take(n.saturating_sub(keep)) {
            let _ = std::fs::remove_dir_all(self.dir.join(old));
        }
    }

    /// The newest complete checkpoint: its state and its directory.
    pub fn latest(&self) -> Result<(RunState, PathBuf), CheckpointError> {
        let latest = self.dir.join("LATEST");
        if !latest.exists() {
            return Err(CheckpointError::None(self.dir.clone()));
        }
        let name = std::fs::read_to_string(&latest).map_err(io(&latest))?;
        let dir = self.dir.join(name.trim());
        let state_path = dir.join("state.json");
        let bytes = std::fs::read(&state_path).map_err(io(&state_path))?;
        let state = serde_json::from_slice(&bytes).map_err(|e| CheckpointError::Corrupt {
            path: state_path,
            message: e.to_string(),
        })?;
        Ok((state, dir))
    }

    /// Reads one file of a checkpoint directory.
    pub fn read(dir: &Path, file: &str) -> Result<Vec<u8>, CheckpointError> {
        let p = dir.join(file);
        std::fs::read(&p).map_err(io(&p))
    }
}

/// A ChaCha8 stream's position, to store in [`RunState::rngs`].
pub fn rng_state(name: &str, rng: &rand_chacha::ChaCha8Rng) -> (String, [u8; 32], u64, u128) {
    (
        name.to_string(),
        rng.get_seed(),
        rng.get_stream(),
        rng.get_word_pos(),
    )
}

/// Restores a stream saved by [`rng_state`].
pub fn restore_rng(state: &RunState, name: &str) -> Option<rand_chacha::ChaCha8Rng> {
    use rand::SeedableRng;
    let (_, seed, stream, pos) = state.rngs.iter().find(|r| r.0 == name)?;
    let mut rng = rand_chacha::ChaCha8Rng::from_seed(*seed);
    rng.set_stream(*stream);
    rng.set_word_pos(*pos);
    Some(rng)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn state(iteration: u64) -> RunState {
        RunState {
            iteration,
            env_steps: iteration * 10,
            episodes: 1,
            seed: 3,
            env: "Hopper-v5".into(),
            algo: "mscv".into(),
            rngs: vec![],
            config_toml: String::new(),
        }
    }

    #[test]
    fn latest_names_the_newest_complete_checkpoint_and_old_ones_are_pruned() {
        let d = std::env::temp_dir().join(format!("mscv-ckpt-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        let c = Checkpoints::new(&d);
        assert!(matches!(c.latest(), Err(CheckpointError::None(_))));
        for i in 1..=5 {
            c.save(&state(i), &[("a.bin", vec![i as u8; 4])]).unwrap();
        }
        let (s, dir) = c.latest().unwrap();
        assert_eq!(s, state(5));
        assert_eq!(Checkpoints::read(&dir, "a.bin").unwrap(), vec![5; 4]);
        let n = std::fs::read_dir(c.dir())
            .unwrap()
            .filter(|e| {
                e.as_ref()
                    .unwrap()
                    .file_name()
                    .to_string_lossy()
                    .starts_with("iter-")
            })
            .count();
        assert_eq!(n, 3);
        // a corrupt state file is an error, not a panic
        std::fs::write(dir.join("state.json"), b"{not json").unwrap();
        assert!(matches!(c.latest(), Err(CheckpointError::Corrupt { .. })));
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn a_restored_rng_continues_the_stream() {
        let mut a = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        let _: u64 = a.random();
        let mut s = state(0);
        s.rngs.push(rng_state("x", &a));
        let mut b = restore_rng(&s, "x").unwrap();
        assert_eq!(a.random::<u64>(), b.random::<u64>());
    }
}
