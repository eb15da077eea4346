//! Conversions between the `mscv.v1` messages and the `mscv-types` structs.
//!
//! Outgoing (`From<types> for message`) conversions move the arrays and cannot fail. Incoming
//! (`TryFrom<message> for types`) conversions check every size against the stated dimensions and
//! every value for finiteness before anything downstream indexes into the arrays, and name the
//! offending field in the error ([`Error::Data`] or [`Error::Invalid`]), which
//! [`to_status`](crate::to_status) answers with INVALID_ARGUMENT.

use mscv_types::{
    Batch, DataError, Segment, SegmentHeader, StepEnd, TransitionBatch, WindowBatch, WirePolicy,
};

use crate::error::Error;
use crate::v1;

impl v1::PolicySnapshot {
    /// The message's fields beside its weights, for the one acceptance path of incoming
    /// policies (`mscv_algo::probe::accept_policy`).
    pub fn wire(&self) -> WirePolicy<'_> {
        WirePolicy {
            version: self.version,
            env_id: &self.env_id,
            obs_dim: self.obs_dim as usize,
            act_dim: self.act_dim as usize,
            weights: &self.weights,
        }
    }
}

/// A dimension on the wire. Saturates instead of wrapping: no real dimension comes near
/// `u32::MAX`, and a saturated one fails the receiver's size checks instead of aliasing a small one.
fn wire_dim(n: usize) -> u32 {
    u32::try_from(n).unwrap_or(u32::MAX)
}

fn check_len(field: &'static str, got: usize, expected: usize) -> Result<(), DataError> {
    if got == expected {
        Ok(())
    } else {
        Err(DataError::BadShape {
            field,
            got,
            expected,
        })
    }
}

fn check_finite(field: &'static str, values: &[f32]) -> Result<(), DataError> {
    match values.iter().position(|x| !x.is_finite()) {
        Some(index) => Err(DataError::NonFinite { field, index }),
        None => Ok(()),
    }
}

/// Size and finiteness of one array.
fn check(field: &'static str, values: &[f32], expected: usize) -> Result<(), DataError> {
    check_len(field, values.len(), expected)?;
    check_finite(field, values)
}

impl From<SegmentHeader> for v1::SegmentHeader {
    fn from(h: SegmentHeader) -> Self {
        v1::SegmentHeader {
            actor_id: h.actor_id,
            env_index: h.env_index,
            episode: h.episode,
            seq: h.seq,
            policy_version: h.policy_version,
            start_step: h.start_step,
            len: h.len,
            obs_dim: h.obs_dim,
            act_dim: h.act_dim,
            flags: h.flags,
            episode_len: h.episode_len,
            episode_return: h.episode_return,
        }
    }
}

impl From<v1::SegmentHeader> for SegmentHeader {
    fn from(h: v1::SegmentHeader) -> Self {
        SegmentHeader {
            actor_id: h.actor_id,
            env_index: h.env_index,
            episode: h.episode,
            seq: h.seq,
            policy_version: h.policy_version,
            start_step: h.start_step,
            len: h.len,
            obs_dim: h.obs_dim,
            act_dim: h.act_dim,
            flags: h.flags,
            episode_len: h.episode_len,
            episode_return: h.episode_return,
        }
    }
}

impl From<Segment> for v1::Segment {
    fn from(s: Segment) -> Self {
        v1::Segment {
            header: Some(s.header.into()),
            obs: s.obs,
            noise: s.noise,
            actions: s.actions,
            logp: s.logp,
            rewards: s.rewards,
            next_obs: s.next_obs,
        }
    }
}

impl From<&Segment> for v1::Segment {
    fn from(s: &Segment) -> Self {
        s.clone().into()
    }
}

/// The segment in a message, with only what [`Segment::validate`] does not check (the header is
/// present, its episode return finite): for a receiver that validates it itself to count a
/// refusal under its reason (replay's table).
pub fn segment_unvalidated(m: v1::Segment) -> Result<Segment, Error> {
    let header: SegmentHeader = m.header.ok_or(Error::MissingField("header"))?.into();
    if !header.episode_return.is_finite() {
        return Err(DataError::NonFinite {
            field: "episode_return",
            index: 0,
        }
        .into());
    }
    Ok(Segment {
        header,
        obs: m.obs,
        noise: m.noise,
        actions: m.actions,
        logp: m.logp,
        rewards: m.rewards,
        next_obs: m.next_obs,
    })
}

/// Checks the segment with [`Segment::validate`] (sizes, flags, finiteness) and the header's
/// episode return for finiteness.
impl TryFrom<v1::Segment> for Segment {
    type Error = Error;

    fn try_from(m: v1::Segment) -> Result<Self, Error> {
        let segment = segment_unvalidated(m)?;
        segment.validate()?;
        Ok(segment)
    }
}

impl From<Batch> for v1::Batch {
    fn from(b: Batch) -> Self {
        v1::Batch {
            policy_version: b.policy_version,
            obs_dim: wire_dim(b.obs_dim),
            act_dim: wire_dim(b.act_dim),
            obs: b.obs,
            noise: b.noise,
            actions: b.actions,
            logp: b.logp,
            rewards: b.rewards,
            boundary: b.ends.iter().map(|e| e.boundary).collect(),
            terminated: b.ends.iter().map(|e| e.terminated).collect(),
            bootstrap_obs: b.bootstrap_obs,
            episode_returns: b.episode_returns,
            episode_lengths: b.episode_lengths,
        }
    }
}

/// Checks every array against `steps = len(rewards)` and the dimensions, that a terminated step
/// is a boundary, that a non-empty batch ends with a boundary (the last step has no next row to
/// bootstrap from otherwise), and finiteness.
impl TryFrom<v1::Batch> for Batch {
    type Error = Error;

    fn try_from(m: v1::Batch) -> Result<Self, Error> {
        let (n, k) = (m.obs_dim as usize, m.act_dim as usize);
        let steps = m.rewards.len();
        check("obs", &m.obs, steps.saturating_mul(n))?;
        check("noise", &m.noise, steps.saturating_mul(k))?;
        check("actions", &m.actions, steps.saturating_mul(k))?;
        check("logp", &m.logp, steps)?;
        check("rewards", &m.rewards, steps)?;
        check_len("boundary", m.boundary.len(), steps)?;
        check_len("terminated", m.terminated.len(), steps)?;
        if let Some(t) = (0..steps).find(|&t| m.terminated[t] && !m.boundary[t]) {
            return Err(Error::Invalid {
                field: "terminated",
                reason: format!("step {t} is terminated but not a boundary"),
            });
        }
        if steps > 0 && !m.boundary[steps - 1] {
            return Err(Error::Invalid {
                field: "boundary",
                reason: "the last step is not a boundary".into(),
            });
        }
        let boundaries = m.boundary.iter().filter(|&&b| b).count();
        check(
            "bootstrap_obs",
            &m.bootstrap_obs,
            boundaries.saturating_mul(n),
        )?;
        check_len(
            "episode_lengths",
            m.episode_lengths.len(),
            m.episode_returns.len(),
        )?;
        if let Some(index) = m.episode_returns.iter().position(|x| !x.is_finite()) {
            return Err(DataError::NonFinite {
                field: "episode_returns",
                index,
            }
            .into());
        }
        let ends = m
            .boundary
            .iter()
            .zip(&m.terminated)
            .map(|(&boundary, &terminated)| StepEnd {
                boundary,
                terminated,
            })
            .collect();
        Ok(Batch {
            policy_version: m.policy_version,
            obs_dim: n,
            act_dim: k,
            obs: m.obs,
            noise: m.noise,
            actions: m.actions,
            logp: m.logp,
            rewards: m.rewards,
            ends,
            bootstrap_obs: m.bootstrap_obs,
            episode_returns: m.episode_returns,
            episode_lengths: m.episode_lengths,
        })
    }
}

impl From<WindowBatch> for v1::WindowBatch {
    fn from(w: WindowBatch) -> Self {
        v1::WindowBatch {
            k: wire_dim(w.k),
            obs_dim: wire_dim(w.obs_dim),
            act_dim: wire_dim(w.act_dim),
            obs: w.obs,
            actions: w.actions,
            rewards: w.rewards,
        }
    }
}

/// Checks `k >= 1`, that `len(rewards)` is a whole number of windows, every array against that
/// count, and finiteness.
impl TryFrom<v1::WindowBatch> for WindowBatch {
    type Error = Error;

    fn try_from(m: v1::WindowBatch) -> Result<Self, Error> {
        let (k, n, a) = (m.k as usize, m.obs_dim as usize, m.act_dim as usize);
        if k == 0 {
            return Err(Error::Invalid {
                field: "k",
                reason: "window length is 0".into(),
            });
        }
        let count = m.rewards.len() / k;
        if count * k != m.rewards.len() {
            return Err(Error::Invalid {
                field: "rewards",
                reason: format!("{} values are not whole windows of {k}", m.rewards.len()),
            });
        }
        // dimensions come from the wire: a product that overflows is a size no array has
        check(
            "obs",
            &m.obs,
            count.saturating_mul(k.saturating_add(1)).saturating_mul(n),
        )?;
        check(
            "actions",
            &m.actions,
            count.saturating_mul(k).saturating_mul(a),
        )?;
        check_finite("rewards", &m.rewards)?;
        Ok(WindowBatch {
            k,
            obs_dim: n,
            act_dim: a,
            obs: m.obs,
            actions: m.actions,
            rewards: m.rewards,
        })
    }
}

impl From<TransitionBatch> for v1::TransitionBatch {
    fn from(t: TransitionBatch) -> Self {
        v1::TransitionBatch {
            obs_dim: wire_dim(t.obs_dim),
            act_dim: wire_dim(t.act_dim),
            obs: t.obs,
            actions: t.actions,
            rewards: t.rewards,
            next_obs: t.next_obs,
            terminated: t.terminated,
            logp: t.logp,
            policy_version: t.policy_version,
        }
    }
}

/// Checks every array against `count = len(rewards)` and the dimensions, and finiteness.
impl TryFrom<v1::TransitionBatch> for TransitionBatch {
    type Error = Error;

    fn try_from(m: v1::TransitionBatch) -> Result<Self, Error> {
        let (n, a) = (m.obs_dim as usize, m.act_dim as usize);
        let count = m.rewards.len();
        check("obs", &m.obs, count.saturating_mul(n))?;
        check("actions", &m.actions, count.saturating_mul(a))?;
        check("rewards", &m.rewards, count)?;
        check("next_obs", &m.next_obs, count.saturating_mul(n))?;
        check_len("terminated", m.terminated.len(), count)?;
        check("logp", &m.logp, count)?;
        check_len("policy_version", m.policy_version.len(), count)?;
        Ok(TransitionBatch {
            obs_dim: n,
            act_dim: a,
            obs: m.obs,
            actions: m.actions,
            rewards: m.rewards,
            next_obs: m.next_obs,
            terminated: m.terminated,
            logp: m.logp,
            policy_version: m.policy_version,
        })
    }
}

#[cfg(test)]
mod tests {
    use mscv_types::flags;
    use tonic::Code;

    use super::*;
    use crate::to_status;

    fn segment(len: usize, flags: u32) -> Segment {
        let (n, m) = (2, 1);
        Segment {
            header: SegmentHeader {
                actor_id: 3,
                env_index: 1,
                episode: 4,
                seq: 9,
                policy_version: 7,
                start_step: 12,
                len: len as u32,
                obs_dim: n as u32,
                act_dim: m as u32,
                flags,
                episode_len: 15,
                episode_return: 2.5,
            },
            // every value distinct, so that a conversion that swaps or reorders fields fails
            obs: ramp(len * n, 0.0),
            noise: ramp(len * m, 1000.0),
            actions: ramp(len * m, 2000.0),
            logp: ramp(len, -3000.0),
            rewards: ramp(len, 4000.0),
            next_obs: ramp(n, 5000.0),
        }
    }

    fn ramp(len: usize, start: f32) -> Vec<f32> {
        (0..len).map(|i| start + i as f32 * 0.5).collect()
    }

    fn batch() -> Batch {
        let mut b = Batch::new(7, 2, 1);
        b.push_segment(&segment(3, flags::TERMINATED), usize::MAX)
            .unwrap();
        b.push_segment(&segment(4, 0), 2).unwrap();
        b
    }

    #[test]
    fn segment_round_trips_through_the_message() {
        let s = segment(3, flags::EPISODE_START | flags::TRUNCATED);
        let m = v1::Segment::from(&s);
        assert_eq!(Segment::try_from(m).unwrap(), s);
    }

    #[test]
    fn segment_with_a_short_array_is_rejected_naming_the_field() {
        let mut m = v1::Segment::from(segment(3, 0));
        m.logp.pop();
        let err = Segment::try_from(m).unwrap_err();
        assert!(matches!(
            err,
            Error::Data(DataError::BadShape {
                field: "logp",
                got: 2,
                expected: 3
            })
        ));
        let status = to_status(&err);
        assert_eq!(status.code(), Code::InvalidArgument);
        assert_eq!(status.message(), "bad shape: logp has 2 values, expected 3");
    }

    #[test]
    fn segment_with_a_header_that_disagrees_with_its_arrays_is_rejected() {
        let mut m = v1::Segment::from(segment(3, 0));
        m.header.as_mut().unwrap().obs_dim = 3;
        assert!(matches!(
            Segment::try_from(m),
            Err(Error::Data(DataError::BadShape { field: "obs", .. }))
        ));
    }

    #[test]
    fn segment_with_nan_is_rejected_naming_field_and_index() {
        let mut m = v1::Segment::from(segment(3, 0));
        m.rewards[1] = f32::NAN;
        let err = Segment::try_from(m).unwrap_err();
        assert_eq!(err.to_string(), "non-finite value in rewards at index 1");
        assert_eq!(to_status(&err).code(), Code::InvalidArgument);

        let mut m = v1::Segment::from(segment(3, flags::TERMINATED));
        m.header.as_mut().unwrap().episode_return = f64::INFINITY;
        assert_eq!(
            Segment::try_from(m).unwrap_err().to_string(),
            "non-finite value in episode_return at index 0"
        );
    }

    #[test]
    fn segment_without_header_or_steps_or_with_bad_flags_is_rejected() {
        let mut m = v1::Segment::from(segment(3, 0));
        m.header = None;
        assert_eq!(
            Segment::try_from(m).unwrap_err().to_string(),
            "missing field header"
        );
        let m = v1::Segment::from(segment(0, 0));
        assert!(matches!(
            Segment::try_from(m),
            Err(Error::Data(DataError::Empty))
        ));
        let m = v1::Segment::from(segment(2, flags::TERMINATED | flags::TRUNCATED));
        assert!(matches!(
            Segment::try_from(m),
            Err(Error::Data(DataError::BadFlags(_)))
        ));
    }

    #[test]
    fn batch_round_trips_through_the_message() {
        let b = batch();
        assert_eq!(Batch::try_from(v1::Batch::from(b.clone())).unwrap(), b);
        let empty = Batch::new(3, 11, 3);
        assert_eq!(
            Batch::try_from(v1::Batch::from(empty.clone())).unwrap(),
            empty
        );
    }

    #[test]
    fn batch_with_bad_sizes_or_structure_is_rejected() {
        let mut m = v1::Batch::from(batch());
        m.bootstrap_obs.pop();
        assert!(matches!(
            Batch::try_from(m),
            Err(Error::Data(DataError::BadShape {
                field: "bootstrap_obs",
                ..
            }))
        ));
        let mut m = v1::Batch::from(batch());
        m.boundary.pop();
        assert!(matches!(
            Batch::try_from(m),
            Err(Error::Data(DataError::BadShape {
                field: "boundary",
                ..
            }))
        ));
        let mut m = v1::Batch::from(batch());
        *m.boundary.last_mut().unwrap() = false;
        m.bootstrap_obs.truncate(2);
        assert_eq!(
            Batch::try_from(m).unwrap_err().to_string(),
            "invalid boundary: the last step is not a boundary"
        );
        let mut m = v1::Batch::from(batch());
        m.terminated[0] = true;
        assert_eq!(
            Batch::try_from(m).unwrap_err().to_string(),
            "invalid terminated: step 0 is terminated but not a boundary"
        );
        let mut m = v1::Batch::from(batch());
        m.noise[4] = f32::NAN;
        assert!(matches!(
            Batch::try_from(m),
            Err(Error::Data(DataError::NonFinite {
                field: "noise",
                index: 4
            }))
        ));
        let mut m = v1::Batch::from(batch());
        m.episode_lengths.push(3);
        assert!(matches!(
            Batch::try_from(m),
            Err(Error::Data(DataError::BadShape {
                field: "episode_lengths",
                ..
            }))
        ));
    }

    fn windows() -> WindowBatch {
        let (k, n, a, count) = (2, 3, 1, 4);
        WindowBatch {
            k,
            obs_dim: n,
            act_dim: a,
            obs: (0..count * (k + 1) * n).map(|x| x as f32).collect(),
            actions: vec![0.1; count * k * a],
            rewards: vec![1.0; count * k],
        }
    }

    #[test]
    fn window_batch_round_trips_and_rejects_bad_sizes() {
        let w = windows();
        assert_eq!(
            WindowBatch::try_from(v1::WindowBatch::from(w.clone())).unwrap(),
            w
        );
        let mut m = v1::WindowBatch::from(windows());
        m.rewards.pop();
        assert!(matches!(
            WindowBatch::try_from(m),
            Err(Error::Invalid {
                field: "rewards",
                ..
            })
        ));
        let mut m = v1::WindowBatch::from(windows());
        m.obs.truncate(9);
        assert!(matches!(
            WindowBatch::try_from(m),
            Err(Error::Data(DataError::BadShape { field: "obs", .. }))
        ));
        let mut m = v1::WindowBatch::from(windows());
        m.k = 0;
        assert!(matches!(
            WindowBatch::try_from(m),
            Err(Error::Invalid { field: "k", .. })
        ));
    }

    fn transitions() -> TransitionBatch {
        let (n, a, count) = (2, 1, 3);
        TransitionBatch {
            obs_dim: n,
            act_dim: a,
            obs: vec![0.5; count * n],
            actions: vec![0.1; count * a],
            rewards: vec![1.0; count],
            next_obs: vec![0.6; count * n],
            terminated: vec![false, false, true],
            logp: vec![-0.3; count],
            policy_version: vec![4, 4, 5],
        }
    }

    #[test]
    fn transition_batch_round_trips_and_rejects_bad_sizes() {
        let t = transitions();
        assert_eq!(
            TransitionBatch::try_from(v1::TransitionBatch::from(t.clone())).unwrap(),
            t
        );
        let mut m = v1::TransitionBatch::from(transitions());
        m.policy_version.pop();
        assert!(matches!(
            TransitionBatch::try_from(m),
            Err(Error::Data(DataError::BadShape {
                field: "policy_version",
                ..
            }))
        ));
        let mut m = v1::TransitionBatch::from(transitions());
        m.next_obs[5] = f32::NEG_INFINITY;
        assert!(matches!(
            TransitionBatch::try_from(m),
            Err(Error::Data(DataError::NonFinite {
                field: "next_obs",
                index: 5
            }))
        ));
    }
}
