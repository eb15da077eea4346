//! The registry of tasks: ids, their constants, and the spec of a made environment.
//!
//! The constants are Gymnasium 1.4.0's v5 defaults: `frame_skip` and the model file from each
//! task's `__init__` (`gymnasium/envs/mujoco/*_v5.py`), `max_episode_steps` from the registration
//! in `gymnasium/envs/__init__.py`, and the `info` keys in the order each `step` builds them.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Deserializer, Serialize, Serializer};

use crate::EnvError;

/// One of the supported tasks, named as in Gymnasium (`"Hopper-v5"`, ...).
///
/// Parses from and prints as its Gymnasium id, and (de)serializes as that string, so configs can
/// say `env = "Hopper-v5"`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum EnvId {
    /// `Hopper-v5`: a one-legged hopper; terminates when it falls.
    Hopper,
    /// `Walker2d-v5`: a planar biped; terminates when it falls.
    Walker2d,
    /// `Swimmer-v5`: a three-link swimmer in a viscous fluid; never terminates.
    Swimmer,
    /// `Reacher-v5`: a two-joint arm reaching a random target; never terminates.
    Reacher,
    /// `HalfCheetah-v5`: a planar runner; never terminates.
    HalfCheetah,
    /// `Ant-v5`: a quadruped; terminates when its torso leaves the healthy height range.
    Ant,
}

/// One bound of a task's healthy region in observation coordinates: the task terminates when
/// `obs[index]` leaves `(lo, hi)` (Hopper-v5's and Walker2d-v5's torso height and angle, Ant-v5's
/// height). `reset` is the coordinate at the model file's initial pose, so that a smoothed rule
/// can size its edge by how far the bound is from where episodes start.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ObsBound {
    pub index: usize,
    pub lo: Option<f64>,
    pub hi: Option<f64>,
    pub reset: f64,
}

impl ObsBound {
    /// The distance from the initial pose to the nearer bound.
    pub fn margin(&self) -> f64 {
        let lo = self.lo.map_or(f64::INFINITY, |lo| self.reset - lo);
        let hi = self.hi.map_or(f64::INFINITY, |hi| hi - self.reset);
        lo.min(hi)
    }
}

impl EnvId {
    /// The observable part of the task's termination rule (empty for tasks that never
    /// terminate). Hopper-v5's state range of +-100 on every other entry is left out: no
    /// healthy motion comes near it, and its velocities are clipped to +-10 in the observation.
    pub fn healthy_bounds(self) -> Vec<ObsBound> {
        crate::tasks::healthy_bounds(self)
    }
}

impl EnvId {
    /// Every task, in registry order.
    pub const ALL: [EnvId; 6] = [
        EnvId::Hopper,
        EnvId::Walker2d,
        EnvId::Swimmer,
        EnvId::Reacher,
        EnvId::HalfCheetah,
        EnvId::Ant,
    ];

    /// The Gymnasium id, e.g. `"Hopper-v5"`.
    pub const fn name(self) -> &'static str {
        match self {
            EnvId::Hopper => "Hopper-v5",
            EnvId::Walker2d => "Walker2d-v5",
            EnvId::Swimmer => "Swimmer-v5",
            EnvId::Reacher => "Reacher-v5",
            EnvId::HalfCheetah => "HalfCheetah-v5",
            EnvId::Ant => "Ant-v5",
        }
    }

    /// The model file in the assets folder (Walker2d-v5 uses `walker2d_v5.xml`, not the v4 file).
    pub const fn model_file(self) -> &'static str {
        match self {
            EnvId::Hopper => "hopper.xml",
            EnvId::Walker2d => "walker2d_v5.xml",
            EnvId::Swimmer => "swimmer.xml",
            EnvId::Reacher => "reacher.xml",
            EnvId::HalfCheetah => "half_cheetah.xml",
            EnvId::Ant => "ant.xml",
        }
    }

    /// MuJoCo steps per environment step.
    pub const fn frame_skip(self) -> usize {
        match self {
            EnvId::Hopper | EnvId::Walker2d | EnvId::Swimmer => 4,
            EnvId::Reacher => 2,
            EnvId::HalfCheetah | EnvId::Ant => 5,
        }
    }

    /// The time limit `gymnasium.make` wraps the task in.
    pub const fn default_max_episode_steps(self) -> usize {
        match self {
            EnvId::Reacher => 50,
            _ => 1000,
        }
    }

    /// Length of the observation vector with the v5 defaults.
    pub const fn obs_dim(self) -> usize {
        match self {
            EnvId::Hopper => 11,
            EnvId::Walker2d | EnvId::HalfCheetah => 17,
            EnvId::Swimmer => 8,
            EnvId::Reacher => 10,
            // qpos without x, y (13) + qvel (14) + clipped cfrc_ext of bodies 1.. (13 x 6)
            EnvId::Ant => 105,
        }
    }

    /// Length of the action vector (the number of actuators).
    pub const fn act_dim(self) -> usize {
        match self {
            EnvId::Hopper => 3,
            EnvId::Walker2d | EnvId::HalfCheetah => 6,
            EnvId::Swimmer | EnvId::Reacher => 2,
            EnvId::Ant => 8,
        }
    }

    /// The reward terms Gymnasium reports in `info`, in its order; they are
    /// [`StepOutcome::terms`](crate::StepOutcome::terms).
    pub const fn reward_terms(self) -> &'static [&'static str] {
        match self {
            EnvId::Hopper | EnvId::Walker2d => &["reward_forward", "reward_ctrl", "reward_survive"],
            EnvId::Swimmer | EnvId::HalfCheetah => &["reward_forward", "reward_ctrl"],
            EnvId::Reacher => &["reward_dist", "reward_ctrl"],
            EnvId::Ant => &[
                "reward_forward",
                "reward_ctrl",
                "reward_contact",
                "reward_survive",
            ],
        }
    }

    /// The other entries of Gymnasium's step `info`, in its order; they are
    /// [`StepOutcome::info`](crate::StepOutcome::info).
    pub const fn info_keys(self) -> &'static [&'static str] {
        match self {
            EnvId::Hopper | EnvId::Walker2d => {
                &["x_position", "z_distance_from_origin", "x_velocity"]
            }
            EnvId::Swimmer | EnvId::Ant => &[
                "x_position",
                "y_position",
                "distance_from_origin",
                "x_velocity",
                "y_velocity",
            ],
            EnvId::Reacher => &[],
            EnvId::HalfCheetah => &["x_position", "x_velocity"],
        }
    }

    /// The known ids, comma separated, for error messages.
    pub fn known() -> String {
        EnvId::ALL.map(EnvId::name).join(", ")
    }
}

impl fmt::Display for EnvId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for EnvId {
    type Err = EnvError;

    /// Parses a Gymnasium id exactly (`"Hopper-v5"`); anything else is
    /// [`EnvError::UnknownId`], whose message lists the known ids.
    fn from_str(id: &str) -> Result<Self, Self::Err> {
        EnvId::ALL
            .into_iter()
            .find(|known| known.name() == id)
            .ok_or_else(|| EnvError::UnknownId {
                id: id.to_owned(),
                known: EnvId::known(),
            })
    }
}

impl Serialize for EnvId {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        serializer.serialize_str(self.name())
    }
}

impl<'de> Deserialize<'de> for EnvId {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        let id = String::deserialize(deserializer)?;
        id.parse().map_err(serde::de::Error::custom)
    }
}

/// What a made environment looks like from outside: sizes, timing and action bounds.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct EnvSpec {
    /// The task.
    pub id: EnvId,
    /// Length of an observation.
    pub obs_dim: usize,
    /// Length of an action.
    pub act_dim: usize,
    /// Steps after which an episode is truncated (the TimeLimit wrapper).
    pub max_episode_steps: usize,
    /// MuJoCo steps per environment step.
    pub frame_skip: usize,
    /// Simulated seconds per environment step: the model's timestep times `frame_skip`.
    pub dt: f64,
    /// Lower action bounds: the actuators' `ctrlrange`. Actions outside are accepted: MuJoCo
    /// clamps them, and the control cost sees them unclamped, as in Gymnasium.
    pub action_low: Vec<f64>,
    /// Upper action bounds, see `action_low`.
    pub action_high: Vec<f64>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_id_parses_back_from_its_name() {
        for id in EnvId::ALL {
            assert_eq!(id.name().parse::<EnvId>().unwrap(), id);
            assert_eq!(id.to_string(), id.name());
        }
    }

    #[test]
    fn unknown_id_error_lists_the_known_ids() {
        let err = "Hopper-v4".parse::<EnvId>().unwrap_err();
        let msg = err.to_string();
        assert!(msg.starts_with("unknown env id 'Hopper-v4'"), "{msg}");
        for id in EnvId::ALL {
            assert!(msg.contains(id.name()), "{msg}");
        }
    }

    #[test]
    fn ids_round_trip_through_serde_as_strings() {
        let json = serde_json::to_string(&EnvId::HalfCheetah).unwrap();
        assert_eq!(json, "\"HalfCheetah-v5\"");
        assert_eq!(
            serde_json::from_str::<EnvId>(&json).unwrap(),
            EnvId::HalfCheetah
        );
        let err = serde_json::from_str::<EnvId>("\"Humanoid-v5\"").unwrap_err();
        assert!(err.to_string().contains("known ids"), "{err}");
    }

    #[test]
    fn reward_terms_fit_in_named_values() {
        for id in EnvId::ALL {
            assert!(id.reward_terms().len() <= crate::NamedValues::CAPACITY);
            assert!(id.info_keys().len() <= crate::NamedValues::CAPACITY);
        }
    }
}
