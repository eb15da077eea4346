//! Finite-but-absurd payloads, as one broken or hostile client would send them: what the
//! `poison` tool sends into a running cluster and the cluster tests insert.

/// An 8-step segment of policy `version`, well formed and finite, whose rewards are 1e30.
pub fn absurd_segment(version: u64, n: usize, m: usize) -> mscv_types::Segment {
    let len = 8usize;
    mscv_types::Segment {
        header: mscv_types::SegmentHeader {
            actor_id: 999,
            env_index: 0,
            episode: 0,
            seq: 0,
            policy_version: version,
            start_step: 0,
            len: len as u32,
            obs_dim: n as u32,
            act_dim: m as u32,
            flags: mscv_types::flags::EPISODE_START,
            episode_len: 0,
            episode_return: 0.0,
        },
        obs: vec![0.1; len * n],
        noise: vec![0.0; len * m],
        actions: vec![0.0; len * m],
        logp: vec![-2.0; len],
        rewards: vec![1e30; len],
        next_obs: vec![0.1; n],
    }
}

/// A value snapshot's bytes with its output layer's weights scaled by `factor`: finite, and for
/// factors up to about 1e4 its values stay within what the data's rewards allow (the judge's
/// bound is 1000 times the largest return they allow), so it passes validation by effect and
/// the judge against the data, yet it explains nothing of the returns. What a value function
/// that collapsed looks like from outside. (A factor of 1000 gave explained variances of -1.6
/// to -16 on a tiny Hopper run: not always past the collapse bound of -10.)
pub fn value_explaining_nothing(value: &[u8], factor: f32) -> mscv_algo::Result<Vec<u8>> {
    let mut v = mscv_algo::ValueSnapshot::from_bytes(value)?;
    if let Some(w) = v.net.weights.last_mut() {
        w.iter_mut().for_each(|x| *x *= factor);
    }
    Ok(v.to_bytes())
}
