//! What a [`crate::Replay`] accepts and how much it holds.

use serde::{Deserialize, Serialize};

use crate::ReplayError;

/// Configuration of a [`crate::Replay`]: validated once, by [`crate::Replay::new`].
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReplayConfig {
    /// Observation size every segment must have.
    pub obs_dim: usize,
    /// Action size every segment must have.
    pub act_dim: usize,
    /// Most steps held. When an insert would exceed it, whole segments are removed, oldest
    /// (first inserted) first. A million Hopper steps take ~80 MB.
    #[serde(default = "default_capacity_steps")]
    pub capacity_steps: usize,
    /// Segments acted by a policy more than this many versions older than the latest announced
    /// one are refused at insert (an actor that lags that far behind is broken or starved).
    /// Stored data never expires by age, only by capacity.
    #[serde(default = "default_max_staleness")]
    pub max_staleness: u64,
}

fn default_capacity_steps() -> usize {
    1_000_000
}

fn default_max_staleness() -> u64 {
    10
}

impl ReplayConfig {
    /// A config for the given dimensions with every other field at its default.
    pub fn new(obs_dim: usize, act_dim: usize) -> Self {
        ReplayConfig {
            obs_dim,
            act_dim,
            capacity_steps: default_capacity_steps(),
            max_staleness: default_max_staleness(),
        }
    }

    /// Checks every field; [`crate::Replay::new`] calls it.
    pub fn validate(&self) -> Result<(), ReplayError> {
        // dims travel as u32 in the segment header
        for (field, dim) in [("obs_dim", self.obs_dim), ("act_dim", self.act_dim)] {
            if dim == 0 || dim > u32::MAX as usize {
                return Err(ReplayError::config(
                    field,
                    format!("must be in 1..={}, got {dim}", u32::MAX),
                ));
            }
        }
        if self.capacity_steps == 0 {
            return Err(ReplayError::config("capacity_steps", "must be positive"));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_validate() {
        assert_eq!(ReplayConfig::new(11, 3).validate(), Ok(()));
    }

    #[test]
    fn zero_dims_and_zero_capacity_are_refused() {
        let mut c = ReplayConfig::new(0, 3);
        assert!(matches!(
            c.validate(),
            Err(ReplayError::InvalidConfig {
                field: "obs_dim",
                ..
            })
        ));
        c.obs_dim = 11;
        c.act_dim = 0;
        assert!(c.validate().is_err());
        c.act_dim = 3;
        c.capacity_steps = 0;
        assert!(matches!(
            c.validate(),
            Err(ReplayError::InvalidConfig {
                field: "capacity_steps",
                ..
            })
        ));
    }
}
