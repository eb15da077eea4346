//! What one step returns.

/// The result of [`Env::step`](crate::Env::step); the observation is read from
/// [`Env::obs`](crate::Env::obs).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepOutcome {
    /// The reward, computed exactly as Gymnasium computes it.
    pub reward: f64,
    /// The task ended (the robot is unhealthy); bootstrapping must stop here.
    pub terminated: bool,
    /// The time limit was reached. As in Gymnasium's `TimeLimit`, this is set on the last allowed
    /// step even when `terminated` is set too.
    pub truncated: bool,
    /// The reward terms of Gymnasium's `info` (`reward_forward`, `reward_ctrl`, ...).
    pub terms: NamedValues,
    /// The rest of Gymnasium's `info` (`x_position`, `x_velocity`, ...).
    pub info: NamedValues,
}

impl StepOutcome {
    /// The episode is over, by termination or truncation: the next call must be a reset.
    pub fn done(&self) -> bool {
        self.terminated || self.truncated
    }
}

/// A short list of named numbers with static names, stored inline (no allocation).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct NamedValues {
    names: &'static [&'static str],
    values: [f64; NamedValues::CAPACITY],
}

impl NamedValues {
    /// The most entries any task reports.
    pub const CAPACITY: usize = 5;

    /// A list with these names, all values zero.
    ///
    /// # Panics
    /// If there are more than [`CAPACITY`](Self::CAPACITY) names.
    pub(crate) fn zeros(names: &'static [&'static str]) -> Self {
        assert!(names.len() <= Self::CAPACITY, "too many named values");
        NamedValues {
            names,
            values: [0.0; Self::CAPACITY],
        }
    }

    /// A list with these names and values.
    pub(crate) fn new<const N: usize>(names: &'static [&'static str], values: [f64; N]) -> Self {
        debug_assert_eq!(names.len(), N, "one value per name");
        let mut out = Self::zeros(names);
        out.values[..N].copy_from_slice(&values);
        out
    }

    /// The names, in Gymnasium's order.
    pub fn names(&self) -> &'static [&'static str] {
        self.names
    }

    /// The values, one per name.
    pub fn values(&self) -> &[f64] {
        &self.values[..self.names.len()]
    }

    /// The value named `name`, if there is one.
    pub fn get(&self, name: &str) -> Option<f64> {
        self.names
            .iter()
            .position(|n| *n == name)
            .map(|i| self.values[i])
    }

    /// `(name, value)` pairs in order.
    pub fn iter(&self) -> impl Iterator<Item = (&'static str, f64)> + '_ {
        self.names
            .iter()
            .copied()
            .zip(self.values().iter().copied())
    }

    /// Number of entries.
    pub fn len(&self) -> usize {
        self.names.len()
    }

    /// True when there are no entries (Reacher's `info` has reward terms only).
    pub fn is_empty(&self) -> bool {
        self.names.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn named_values_look_up_by_name_in_order() {
        let v = NamedValues::new(&["a", "b"], [1.5, -2.0]);
        assert_eq!(v.get("b"), Some(-2.0));
        assert_eq!(v.get("c"), None);
        assert_eq!(v.values(), &[1.5, -2.0]);
        assert_eq!(v.iter().collect::<Vec<_>>(), vec![("a", 1.5), ("b", -2.0)]);
        assert_eq!(v.len(), 2);
        assert!(NamedValues::zeros(&[]).is_empty());
    }
}
