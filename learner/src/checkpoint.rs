//! Atomic checkpoints: a directory per saved iteration, made complete under a temporary name and
//! then renamed, and a `LATEST` file naming the newest complete one, itself replaced atomically.
//! A process killed at any moment leaves either the previous checkpoint or the new one, never a
//! half-written one. `LATEST` is a hint for readers: `--resume` scans the `iter-*` directories
//! newest first and takes the newest that loads, warning about each broken one it skips, so a
//! corrupt or missing newest checkpoint falls back to the previous one.
//!
//! A run directory holds one run: a fresh start into a directory that holds one is refused
//! ([`RunDirMode::Fresh`]), unless the caller asks to move it aside ([`RunDirMode::Restart`]).
//!
//! The distributed learner publishes every iteration but checkpoints every
//! `checkpoint_every`: before each publication it records the version in `PUBLISHED`
//! ([`Checkpoints::record_published`]), so that a learner resumed from an older checkpoint
//! names its policy past every version its predecessor let out (followers skip versions they
//! have seen, and those numbers named weights that are lost).
//!
//! ```text
//! <run>/checkpoints/LATEST            "iter-000040"
//! <run>/checkpoints/PUBLISHED         "43"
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
    /// Every checkpoint directory failed to load; each is named with its error.
    #[error("no usable checkpoint in {dir}: {tried}")]
    NoneUsable { dir: PathBuf, tried: String },
    /// `--resume` from a checkpoint of another task or algorithm.
    #[error("checkpoint in {dir} is for {saved}, not {wanted}")]
    Mismatch {
        dir: PathBuf,
        saved: String,
        wanted: String,
    },
    /// A fresh start into a directory that already holds a run.
    #[error(
        "{} already holds a run ({what}); pass --resume to continue it, or --restart to move it aside (to <dir>.replaced-<time>) and start over",
        dir.display()
    )]
    Occupied { dir: PathBuf, what: String },
}

/// How a run directory is opened.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum RunDirMode {
    /// A new run; refused if the directory holds one.
    #[default]
    Fresh,
    /// Continue from the newest usable checkpoint (or from zero if there is none).
    Resume,
    /// A new run; a run already in the directory is moved aside first.
    Restart,
}

/// What in `run_dir` says that a run was made there, if anything.
fn previous_run(run_dir: &Path) -> Option<String> {
    let mut what = Vec::new();
    let n = Checkpoints::new(run_dir).list().len();
    if n > 0 {
        what.push(format!("{n} checkpoints"));
    }
    let rows = std::fs::read_to_string(run_dir.join("metrics.csv"))
        .map(|t| t.lines().count().saturating_sub(1))
        .unwrap_or(0);
    if rows > 0 {
        what.push(format!("{rows} rows of metrics.csv"));
    }
    (!what.is_empty()).then(|| what.join(", "))
}

/// Makes `run_dir` ready for a run in `mode`: refuses to start fresh over a previous run,
/// moves one aside for a restart (saying so), and removes what dead writers left behind.
pub fn prepare_run_dir(run_dir: &Path, mode: RunDirMode) -> Result<(), CheckpointError> {
    match (mode, previous_run(run_dir)) {
        (RunDirMode::Fresh, Some(what)) => {
            return Err(CheckpointError::Occupied {
                dir: run_dir.to_path_buf(),
                what,
            });
        }
        (RunDirMode::Restart, Some(what)) => {
            let secs = std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.as_secs());
            let mut aside = run_dir.as_os_str().to_owned();
            aside.push(format!(".replaced-{secs}"));
            let aside = PathBuf::from(aside);
            std::fs::rename(run_dir, &aside).map_err(io(run_dir))?;
            tracing::warn!(
                previous = %what,
                moved_to = %aside.display(),
                "--restart: the previous run in {} was moved aside",
                run_dir.display()
            );
        }
        _ => {}
    }
    std::fs::create_dir_all(run_dir).map_err(io(run_dir))?;
    remove_dead_temps(run_dir);
    remove_dead_temps(&run_dir.join("checkpoints"));
    Ok(())
}

/// The writer's pid in a temporary name `.<name>.tmp<pid>`, if it has one.
fn temp_owner(name: &str) -> Option<Option<u32>> {
    if !name.starts_with('.') {
        return None;
    }
    let (_, pid) = name.rsplit_once(".tmp")?;
    Some(pid.parse().ok())
}

/// Removes the temporary files and directories of writers that are no longer running: a
/// writer killed mid-checkpoint leaves one behind, and nothing else would ever delete it.
fn remove_dead_temps(dir: &Path) {
    let Ok(rd) = std::fs::read_dir(dir) else {
        return;
    };
    let me = std::process::id();
    for e in rd.filter_map(|e| e.ok()) {
        let Ok(name) = e.file_name().into_string() else {
            continue;
        };
        let Some(owner) = temp_owner(&name) else {
            continue;
        };
        let alive =
            owner.is_some_and(|pid| pid != me && Path::new(&format!("/proc/{pid}")).exists());
        if alive {
            continue;
        }
        let p = e.path();
        let removed = if p.is_dir() {
            std::fs::remove_dir_all(&p)
        } else {
            std::fs::remove_file(&p)
        };
        match removed {
            Ok(()) => tracing::info!(path = %p.display(), "removed a dead writer's temporary file"),
            Err(err) => tracing::warn!(path = %p.display(), %err, "cannot remove a temporary file"),
        }
    }
}

/// The files of a checkpoint directory, for messages about a broken one.
fn listing(dir: &Path) -> String {
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .map(|rd| {
            rd.filter_map(|e| e.ok())
                .map(|e| {
                    let len = e.metadata().map_or(0, |m| m.len());
                    format!("{} ({len} B)", e.file_name().to_string_lossy())
                })
                .collect()
        })
        .unwrap_or_default();
    names.sort();
    if names.is_empty() {
        "no files".into()
    } else {
        names.join(", ")
    }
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
    /// Policy updates done. The policy in the checkpoint has this version, or a newer one after
    /// a resume that skipped versions its predecessor had published
    /// ([`Checkpoints::record_published`]).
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
    mscv_types::durable::sync_dir(path).map_err(io(path))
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

    /// Renames the checkpoints newer than `iteration` (those a resume skipped as broken) to
    /// `broken-iter-*`, so that they are kept for inspection but neither resumed from nor
    /// counted when old checkpoints are pruned.
    pub fn set_aside_newer(&self, iteration: u64) {
        for (it, dir) in self.list() {
            if it <= iteration {
                continue;
            }
            let to = self.dir.join(format!("broken-iter-{it:06}"));
            let _ = std::fs::remove_dir_all(&to);
            match std::fs::rename(&dir, &to) {
                Ok(()) => {
                    tracing::warn!(from = %dir.display(), to = %to.display(), "set a broken checkpoint aside")
                }
                Err(e) => {
                    tracing::warn!(dir = %dir.display(), error = %e, "cannot set a broken checkpoint aside")
                }
            }
        }
    }

    /// Writes a complete checkpoint for `state.iteration` and points `LATEST` at it. A write
    /// that fails (a full disk) leaves the checkpoints as they were, and removes what it had
    /// written, so that it holds no space a retry needs.
    pub fn save(
        &self,
        state: &RunState,
        files: &[(&str, Vec<u8>)],
    ) -> Result<PathBuf, CheckpointError> {
        let name = format!("iter-{:06}", state.iteration);
        let tmp = self.dir.join(format!(".{name}.tmp{}", std::process::id()));
        let saved = self.save_via(&tmp, &name, state, files);
        if saved.is_err() {
            let _ = std::fs::remove_dir_all(&tmp);
        }
        saved
    }

    fn save_via(
        &self,
        tmp: &Path,
        name: &str,
        state: &RunState,
        files: &[(&str, Vec<u8>)],
    ) -> Result<PathBuf, CheckpointError> {
        std::fs::create_dir_all(&self.dir).map_err(io(&self.dir))?;
        let tmp = tmp.to_path_buf();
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
        let dest = self.dir.join(name);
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

    /// The checkpoint directories, newest first, by the iteration in their name (never by
    /// the name's spelling, so that a wider number sorts right).
    pub fn list(&self) -> Vec<(u64, PathBuf)> {
        let Ok(rd) = std::fs::read_dir(&self.dir) else {
            return Vec::new();
        };
        let mut out: Vec<(u64, PathBuf)> = rd
            .filter_map(|e| e.ok())
            .filter_map(|e| {
                let name = e.file_name().into_string().ok()?;
                let it = name.strip_prefix("iter-")?.parse().ok()?;
                e.path().is_dir().then(|| (it, e.path()))
            })
            .collect();
        out.sort_by_key(|c| std::cmp::Reverse(c.0));
        out
    }

    /// Keeps the newest `keep` checkpoints.
    fn prune(&self, keep: usize) {
        for (_, old) in self.list().into_iter().skip(keep) {
            let _ = std::fs::remove_dir_all(old);
        }
    }

    fn read_state(dir: &Path) -> Result<RunState, CheckpointError> {
        let state_path = dir.join("state.json");
        let bytes = std::fs::read(&state_path).map_err(io(&state_path))?;
        serde_json::from_slice(&bytes).map_err(|e| CheckpointError::Corrupt {
            path: state_path,
            message: e.to_string(),
        })
    }

    /// The newest checkpoint whose state reads: its state and its directory.
    pub fn latest(&self) -> Result<(RunState, PathBuf), CheckpointError> {
        self.newest_usable(None, |_, _| Ok::<_, CheckpointError>(()))?
            .map(|(s, d, ())| (s, d))
            .ok_or_else(|| CheckpointError::None(self.dir.clone()))
    }

    /// The newest checkpoint that `load` accepts, with what it loaded; `None` if the
    /// directory holds no checkpoint. Each one that fails (its state, or `load`) is skipped
    /// with a warning naming its files, so a corrupt newest checkpoint falls back to the one
    /// before; if all fail, the error names each. `expect` = (env, algo) refuses, without
    /// falling back, a checkpoint of another run.
    pub fn newest_usable<T, E: std::fmt::Display>(
        &self,
        expect: Option<(&str, &str)>,
        mut load: impl FnMut(&RunState, &Path) -> Result<T, E>,
    ) -> Result<Option<(RunState, PathBuf, T)>, CheckpointError> {
        let hint = std::fs::read_to_string(self.dir.join("LATEST"))
            .ok()
            .map(|s| s.trim().to_string());
        let candidates = self.list();
        let mut tried = Vec::new();
        for (it, dir) in &candidates {
            let attempt = Self::read_state(dir).and_then(|state| {
                if state.iteration != *it {
                    return Err(CheckpointError::Corrupt {
                        path: dir.join("state.json"),
                        message: format!(
                            "iteration {} in a directory named for {it}",
                            state.iteration
                        ),
                    });
                }
                if let Some((env, algo)) = expect
                    && (state.env != env || state.algo != algo)
                {
                    return Err(CheckpointError::Mismatch {
                        dir: dir.clone(),
                        saved: format!("{} {}", state.env, state.algo),
                        wanted: format!("{env} {algo}"),
                    });
                }
                Ok(state)
            });
            let state = match attempt {
                Ok(s) => s,
                Err(e @ CheckpointError::Mismatch { .. }) => return Err(e),
                Err(e) => {
                    tracing::warn!(checkpoint = %dir.display(), files = %listing(dir), error = %e, "skipping a broken checkpoint");
                    tried.push(format!("{}: {e}", dir.display()));
                    continue;
                }
            };
            match load(&state, dir) {
                Ok(t) => {
                    let name = dir.file_name().map(|n| n.to_string_lossy().into_owned());
                    if hint.is_some() && hint != name {
                        tracing::warn!(latest = ?hint, using = ?name, "LATEST does not name the newest usable checkpoint");
                    }
                    return Ok(Some((state, dir.clone(), t)));
                }
                Err(e) => {
                    tracing::warn!(checkpoint = %dir.display(), files = %listing(dir), error = %e, "skipping a checkpoint that does not load");
                    tried.push(format!("{}: {e}", dir.display()));
                }
            }
        }
        if candidates.is_empty() {
            Ok(None)
        } else {
            Err(CheckpointError::NoneUsable {
                dir: self.dir.clone(),
                tried: tried.join("; "),
            })
        }
    }

    /// Records, durably, that policy `version` is about to leave this learner; called before
    /// each publication, so that the record is never behind what followers saw.
    pub fn record_published(&self, version: u64) -> Result<(), CheckpointError> {
        let path = self.dir.join("PUBLISHED");
        mscv_types::durable::write_atomic(&path, version.to_string().as_bytes()).map_err(io(&path))
    }

    /// The newest version [`Checkpoints::record_published`] recorded, if any.
    pub fn published(&self) -> Result<Option<u64>, CheckpointError> {
        let path = self.dir.join("PUBLISHED");
        match std::fs::read_to_string(&path) {
            Ok(s) => s
                .trim()
                .parse()
                .map(Some)
                .map_err(|e| CheckpointError::Corrupt {
                    path: path.clone(),
                    message: format!(
                        "{e} in {s:?}: it should hold the newest published policy version (remove \
                         it only if no actor or model trainer still follows this run)"
                    ),
                }),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(io(&path)(e)),
        }
    }

    /// This run's incarnation: a random number drawn when the run began, in `INCARNATION` beside
    /// `PUBLISHED` (written at once, so that a resume between checkpoints keeps it). Every policy
    /// this learner publishes carries it: a learner that lost its run directory numbers from 0
    /// again under a new one, and its followers take those versions instead of skipping them as
    /// seen.
    pub fn incarnation(&self) -> Result<u64, CheckpointError> {
        let path = self.dir.join("INCARNATION");
        match std::fs::read_to_string(&path) {
            Ok(s) => s
                .trim()
                .parse::<u64>()
                .ok()
                .filter(|&i| i != 0)
                .ok_or_else(|| CheckpointError::Corrupt {
                    path: path.clone(),
                    message: format!(
                        "{s:?}: it should hold this run's incarnation, a non-zero number (removing \
                         it makes followers see a new publisher)"
                    ),
                }),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                // 0 means "not known" on the wire
                let drawn = rand::random::<u64>().max(1);
                std::fs::create_dir_all(&self.dir).map_err(io(&self.dir))?;
                mscv_types::durable::write_atomic(&path, drawn.to_string().as_bytes())
                    .map_err(io(&path))?;
                Ok(drawn)
            }
            Err(e) => Err(io(&path)(e)),
        }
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
    fn the_published_mark_keeps_the_newest_version_and_a_garbled_one_is_an_error() {
        let tmp = tempfile::tempdir().unwrap();
        let c = Checkpoints::new(&tmp.path().join("run"));
        assert_eq!(c.published().unwrap(), None);
        c.record_published(7).unwrap();
        c.record_published(8).unwrap();
        assert_eq!(c.published().unwrap(), Some(8));
        // not a checkpoint: resumes and pruning do not see it
        c.save(&state(1), &[("a.bin", vec![1; 4])]).unwrap();
        assert_eq!(c.list().len(), 1);
        std::fs::write(c.dir().join("PUBLISHED"), "eight").unwrap();
        let e = c.published().unwrap_err().to_string();
        assert!(e.contains("PUBLISHED") && e.contains("eight"), "{e}");
    }

    #[test]
    fn the_incarnation_is_drawn_once_and_kept() {
        let tmp = tempfile::tempdir().unwrap();
        let c = Checkpoints::new(&tmp.path().join("run"));
        let first = c.incarnation().unwrap();
        assert_ne!(first, 0);
        assert_eq!(
            Checkpoints::new(&tmp.path().join("run"))
                .incarnation()
                .unwrap(),
            first
        );
        // another run directory is another publisher
        let other = Checkpoints::new(&tmp.path().join("other"))
            .incarnation()
            .unwrap();
        assert_ne!(other, first);
        std::fs::write(c.dir().join("INCARNATION"), "0").unwrap();
        assert!(c.incarnation().is_err());
    }

    #[test]
    fn latest_names_the_newest_complete_checkpoint_and_old_ones_are_pruned() {
        let tmp = tempfile::tempdir().unwrap();
        let d = tmp.path().join("run");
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
        // a corrupt newest state falls back to the one before; all corrupt is an error
        // naming each, not a panic and not a silent fresh start
        std::fs::write(dir.join("state.json"), b"{not json").unwrap();
        assert_eq!(c.latest().unwrap().0, state(4));
        for (_, d) in c.list() {
            std::fs::write(d.join("state.json"), b"{not json").unwrap();
        }
        match c.latest() {
            Err(CheckpointError::NoneUsable { tried, .. }) => {
                for it in ["iter-000003", "iter-000004", "iter-000005"] {
                    assert!(tried.contains(it), "{tried}");
                }
            }
            other => panic!("{other:?}"),
        }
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
