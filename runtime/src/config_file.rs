//! Defaults, then a TOML file, then flags: the one way every binary layers its configuration.
//!
//! A config struct is `#[serde(default, deny_unknown_fields)]`, so a key the file leaves out
//! keeps its default and an unknown or mistyped key is an error that names it and the file.
//! The flags a user gave on the command line (clap's `Option` fields) then replace single
//! fields with [`apply_flags!`](crate::apply_flags). Merging through a generic value tree was
//! not an option: TOML cannot hold a `u64` above `i64::MAX`, which seeds and step limits may
//! be.

use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;

/// A config file that cannot be read or does not parse into its config struct.
#[derive(Debug, thiserror::Error)]
pub enum ConfigFileError {
    #[error("cannot read config file {}: {source}", path.display())]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The message names the key that is unknown, mistyped or out of its type's range.
    #[error("bad config file {}: {message}", path.display())]
    Parse { path: PathBuf, message: String },
}

impl ConfigFileError {
    pub fn path(&self) -> &Path {
        match self {
            ConfigFileError::Read { path, .. } | ConfigFileError::Parse { path, .. } => path,
        }
    }
}

fn read_text(path: &Path) -> Result<String, ConfigFileError> {
    std::fs::read_to_string(path).map_err(|source| ConfigFileError::Read {
        path: path.into(),
        source,
    })
}

fn parse_error(path: &Path, e: impl std::fmt::Display) -> ConfigFileError {
    ConfigFileError::Parse {
        path: path.into(),
        message: e.to_string(),
    }
}

/// The file as a TOML table, for configs that rewrite keys before they are typed (presets, or
/// the keys one process takes from another's file).
pub fn read_table(path: &Path) -> Result<toml::Table, ConfigFileError> {
    read_text(path)?
        .parse::<toml::Table>()
        .map_err(|e| parse_error(path, e))
}

/// A table (from `path`) typed as `T`; keys it lacks take `T`'s defaults.
pub fn from_table<T: DeserializeOwned>(
    path: &Path,
    table: toml::Table,
) -> Result<T, ConfigFileError> {
    T::deserialize(table).map_err(|e| parse_error(path, e))
}

/// The file typed as `T`; an error shows the line and names the key.
pub fn read<T: DeserializeOwned>(path: &Path) -> Result<T, ConfigFileError> {
    toml::from_str(&read_text(path)?).map_err(|e| parse_error(path, e))
}

/// The file typed as `T`, or `T`'s defaults when no file is given.
pub fn file_or_default<T: DeserializeOwned + Default>(
    path: Option<&Path>,
) -> Result<T, ConfigFileError> {
    path.map_or_else(|| Ok(T::default()), read)
}

/// `over`'s keys replace `base`'s, except that two tables merge key by key.
pub fn merge_tables(base: &mut toml::Table, over: toml::Table) {
    for (k, v) in over {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge_tables(b, o),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

/// A secret as a config fit for the log shows it: `<redacted>` if set.
pub fn redacted(secret: &Option<String>) -> Option<String> {
    secret.as_ref().map(|_| "<redacted>".to_string())
}

/// Every flag the user gave replaces its config field: `apply_flags!(config, args; flag =>
/// field.path, ...)`. A flag is an `Option`; its value goes in with `Into`, so an
/// `Option<String>` field takes a `--token` given as `String`.
#[macro_export]
macro_rules! apply_flags {
    ($config:expr, $flags:expr; $($flag:ident => $($field:ident).+),* $(,)?) => {
        $(
            if let Some(v) = &$flags.$flag {
                $config.$($field).+ = ::core::clone::Clone::clone(v).into();
            }
        )*
    };
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde::Deserialize;

    #[derive(Debug, Default, Deserialize, PartialEq)]
    #[serde(default, deny_unknown_fields)]
    struct Inner {
        depth: u32,
        name: String,
    }

    #[derive(Debug, Default, Deserialize, PartialEq)]
    #[serde(default, deny_unknown_fields)]
    struct Config {
        seed: u64,
        token: Option<String>,
        inner: Inner,
    }

    struct Flags {
        seed: Option<u64>,
        token: Option<String>,
        depth: Option<u32>,
        name: Option<String>,
    }

    /// `text` in a file of a directory of the test's own, removed when the guard drops.
    fn write(text: &str) -> (tempfile::TempDir, PathBuf) {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.toml");
        std::fs::write(&path, text).unwrap();
        (dir, path)
    }

    #[test]
    fn defaults_then_the_file_then_the_flags() {
        let (_d, path) = write("seed = 3\n[inner]\nname = \"file\"\n");
        let mut c: Config = file_or_default(Some(&path)).unwrap();
        assert_eq!(
            (c.seed, c.inner.depth, c.inner.name.as_str()),
            (3, 0, "file")
        );
        let flags = Flags {
            seed: Some(u64::MAX),
            token: Some("t".into()),
            depth: Some(7),
            name: None,
        };
        apply_flags!(c, flags; seed => seed, token => token, depth => inner.depth, name => inner.name);
        assert_eq!(
            c,
            Config {
                seed: u64::MAX,
                token: Some("t".into()),
                inner: Inner {
                    depth: 7,
                    name: "file".into()
                }
            }
        );
        assert_eq!(file_or_default::<Config>(None).unwrap(), Config::default());
    }

    #[test]
    fn an_unknown_key_a_missing_file_and_bad_toml_are_errors_that_name_them() {
        let (_d, path) = write("[inner]\ndepht = 3\n");
        let e = read::<Config>(&path).unwrap_err();
        assert!(matches!(e, ConfigFileError::Parse { .. }));
        let msg = e.to_string();
        assert!(msg.contains("depht") && msg.contains("c.toml"), "{msg}");
        let e = read::<Config>(&path.with_file_name("absent.toml")).unwrap_err();
        assert!(matches!(e, ConfigFileError::Read { .. }), "{e}");
        assert!(e.path().ends_with("absent.toml"));
        let (_d2, path) = write("seed = \n");
        assert!(matches!(
            read::<Config>(&path),
            Err(ConfigFileError::Parse { .. })
        ));
        let (_d3, path) = write("seed = -1\n");
        let msg = read::<Config>(&path).unwrap_err().to_string();
        assert!(msg.contains("seed") || msg.contains("-1"), "{msg}");
    }

    #[test]
    fn tables_merge_key_by_key() {
        let mut base: toml::Table = "a = 1\n[t]\nx = 1\ny = 2\n".parse().unwrap();
        merge_tables(&mut base, "b = 2\n[t]\ny = 3\n".parse().unwrap());
        let want: toml::Table = "a = 1\nb = 2\n[t]\nx = 1\ny = 3\n".parse().unwrap();
        assert_eq!(base, want);
    }
}
