//! What a [`crate::Replay`] accepts and how much it holds.

use serde::{Deserialize, Serialize};

use crate::ReplayError;

/// Configuration of a [`crate::Replay`]: validated once, by [`crate::Replay::new`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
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
    /// What data that can be real looks like: a segment with a value beyond these is refused
    /// (`out_of_bounds`), so that one bad actor cannot poison what the model and the value
    /// function learn from.
    #[serde(default)]
    pub bounds: DataBounds,
    /// Largest forward jump of a stream's sequence number taken as segments lost on the way;
    /// a larger one is refused (`seq_jump`) and changes nothing. Actors number their segments
    /// one by one and retry what they send, so a real loss is a handful of segments; a jump
    /// to near 2^64 is a forged or corrupted header that would otherwise lock the real
    /// stream out.
    #[serde(default = "default_max_seq_gap")]
    pub max_seq_gap: u64,
    /// Most `(actor_id, env_index)` streams whose last sequence number is kept; a new stream
    /// beyond it makes room by forgetting the one accepted from least recently (counted in
    /// `evicted_streams`; a forgotten stream that comes back is taken as first seen).
    #[serde(default = "default_max_streams")]
    pub max_streams: usize,
}

/// Bounds on the values of accepted segments: absolute ones, and one against the running
/// statistics of what was accepted so far. The defaults are orders of magnitude beyond what any
/// of the v5 tasks produces (docs/FAULTS.md, "Finite but absurd"), so they refuse only data no
/// simulator and no Gaussian policy with `log_std <= 2` makes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DataBounds {
    /// Largest |reward| of one step. The tasks' per-step rewards stay within a few thousand
    /// even under the widest Gaussian policy (Ant's control cost, 0.5 |a|^2 on the unclipped
    /// action, is the largest term); with a sane policy within ~±50.
    pub max_abs_reward: f64,
    /// Largest |component| of an observation. MuJoCo's velocities in these tasks stay within
    /// a few hundred; Hopper's and Walker2d's are clipped at 10.
    pub max_abs_obs: f64,
    /// Largest |component| of an action as acted (before the task clips it to its range).
    pub max_abs_action: f64,
    /// A reward or observation component farther than this many standard deviations (at
    /// least 1 each: a component that has not moved yet may move by this much) from the mean
    /// of the steps accepted so far is refused, once `outlier_min_steps` were accepted.
    /// 0 turns the check off.
    pub outlier_sigmas: f64,
    pub outlier_min_steps: u64,
}

impl Default for DataBounds {
    fn default() -> Self {
        DataBounds {
            max_abs_reward: 1e6,
            max_abs_obs: 1e6,
            max_abs_action: 1e4,
            outlier_sigmas: 1000.0,
            outlier_min_steps: 1000,
        }
    }
}

impl DataBounds {
    /// Checks every field, naming the first bad one.
    pub fn validate(&self) -> Result<(), ReplayError> {
        for (field, v) in [
            ("bounds.max_abs_reward", self.max_abs_reward),
            ("bounds.max_abs_obs", self.max_abs_obs),
            ("bounds.max_abs_action", self.max_abs_action),
        ] {
            if v.is_nan() || v <= 0.0 {
                return Err(ReplayError::config(
                    field,
                    format!("must be positive, got {v}"),
                ));
            }
        }
        if !(self.outlier_sigmas >= 0.0 && self.outlier_sigmas.is_finite()) {
            return Err(ReplayError::config(
                "bounds.outlier_sigmas",
                format!(
                    "must be finite and >= 0 (0: off), got {}",
                    self.outlier_sigmas
                ),
            ));
        }
        Ok(())
    }
}

fn default_capacity_steps() -> usize {
    1_000_000
}

fn default_max_staleness() -> u64 {
    10
}

fn default_max_seq_gap() -> u64 {
    4096
}

fn default_max_streams() -> usize {
    65_536
}

impl ReplayConfig {
    /// A config for the given dimensions with every other field at its default.
    pub fn new(obs_dim: usize, act_dim: usize) -> Self {
        ReplayConfig {
            obs_dim,
            act_dim,
            capacity_steps: default_capacity_steps(),
            max_staleness: default_max_staleness(),
            bounds: DataBounds::default(),
            max_seq_gap: default_max_seq_gap(),
            max_streams: default_max_streams(),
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
        if self.max_streams == 0 {
            return Err(ReplayError::config("max_streams", "must be positive"));
        }
        self.bounds.validate()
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
