//! numpy's float64 arithmetic where its order of operations differs from a plain loop.
//!
//! Bit-exact rewards need the same rounding sequence as the Python side, and two numpy calls the
//! tasks use do not add left to right:
//!
//! - `np.sum` over a contiguous float64 array is numpy's `pairwise_sum_DOUBLE`
//!   (`numpy/_core/src/umath/loops_utils.h.src`): below 8 elements a plain loop from `0.0`; up to
//!   128, eight interleaved accumulators combined as a tree, then the remainder; above, split in
//!   two halves rounded down to a multiple of 8 and recursed. The reduction starts from the add
//!   identity, not from the first element (checked against numpy 2 on random arrays).
//! - `np.linalg.norm(x)` of a vector is `sqrt(x.dot(x))`, and `dot` is BLAS `ddot`. numpy's
//!   bundled OpenBLAS runs vectors shorter than its SIMD block (16) through a scalar tail loop
//!   that its compiler contracts into fused multiply-adds: `dot = fma(x[i], x[i], dot)` from
//!   `0.0`. That is the default here ([`NormRounding::Fused`]). It is not a property of numpy
//!   alone: OpenBLAS picks its kernel for the CPU it runs on, and on other machines the same
//!   numpy wheel rounds each square before adding it ([`NormRounding::Unfused`]). Only the last
//!   bit of a norm differs, but parity is bit for bit, so the recorder probes which of the two
//!   the local numpy does and the parity tests set the same with [`set_norm_rounding`].

use std::sync::atomic::{AtomicU8, Ordering};

/// How the dot product inside `np.linalg.norm` of a short vector rounds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NormRounding {
    /// `dot = fma(x[i], x[i], dot)`: one rounding per element.
    Fused,
    /// `dot = dot + x[i] * x[i]`: the square is rounded, then the sum.
    Unfused,
}

impl std::str::FromStr for NormRounding {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "fused" => Ok(NormRounding::Fused),
            "unfused" => Ok(NormRounding::Unfused),
            other => Err(format!(
                "unknown norm rounding {other:?} (expected \"fused\" or \"unfused\")"
            )),
        }
    }
}

static NORM_ROUNDING: AtomicU8 = AtomicU8::new(0);

/// Sets how [`norm`] rounds, for the whole process: to mirror the numpy a reference trace was
/// recorded with. Training does not care (the two differ in the last bit).
pub fn set_norm_rounding(r: NormRounding) {
    NORM_ROUNDING.store(r as u8, Ordering::Relaxed);
}

/// How [`norm`] rounds now; [`NormRounding::Fused`] unless set.
pub fn norm_rounding() -> NormRounding {
    match NORM_ROUNDING.load(Ordering::Relaxed) {
        0 => NormRounding::Fused,
        _ => NormRounding::Unfused,
    }
}

/// `np.sum(f(a))` for a contiguous float64 array `a`, with `f` applied elementwise first (as
/// `np.square` or `np.clip` make a new array before the sum).
pub fn pairwise_sum_by(a: &[f64], f: impl Fn(f64) -> f64 + Copy) -> f64 {
    // numpy's PW_BLOCKSIZE
    const BLOCK: usize = 128;
    let n = a.len();
    if n < 8 {
        let mut res = 0.0;
        for &x in a {
            res += f(x);
        }
        res
    } else if n <= BLOCK {
        let mut r = [0.0f64; 8];
        for (acc, &x) in r.iter_mut().zip(&a[..8]) {
            *acc = f(x);
        }
        let whole = n - n % 8;
        let mut i = 8;
        while i < whole {
            for (j, acc) in r.iter_mut().enumerate() {
                *acc += f(a[i + j]);
            }
            i += 8;
        }
        let mut res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
        for &x in &a[whole..] {
            res += f(x);
        }
        res
    } else {
        let mut half = n / 2;
        half -= half % 8;
        pairwise_sum_by(&a[..half], f) + pairwise_sum_by(&a[half..], f)
    }
}

/// `np.sum(a)` for a contiguous float64 array.
pub fn sum(a: &[f64]) -> f64 {
    pairwise_sum_by(a, |x| x)
}

/// `np.sum(np.square(a))`: each square is rounded before it is added (no fusing).
pub fn sum_of_squares(a: &[f64]) -> f64 {
    pairwise_sum_by(a, |x| x * x)
}

/// `np.linalg.norm(a)` for a short float64 vector (fewer than 16 elements), see the module doc.
pub fn norm(a: &[f64]) -> f64 {
    norm_with(a, norm_rounding())
}

/// [`norm`] with the rounding given.
pub fn norm_with(a: &[f64], rounding: NormRounding) -> f64 {
    debug_assert!(a.len() < 16, "only the scalar ddot path is mirrored");
    let mut dot = 0.0f64;
    match rounding {
        NormRounding::Fused => {
            for &x in a {
                dot = x.mul_add(x, dot);
            }
        }
        NormRounding::Unfused => {
            for &x in a {
                dot += x * x;
            }
        }
    }
    dot.sqrt()
}

/// `np.clip(x, low, high)` for one element: NaN stays NaN.
pub fn clip(x: f64, low: f64, high: f64) -> f64 {
    x.clamp(low, high)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Values whose sum depends on the order of additions.
    fn awkward(n: usize) -> Vec<f64> {
        (0..n)
            .map(|i| {
                let i = i as f64;
                (1.0 + i * 0.37).sin() * 10f64.powf((i * 1.7).sin() * 6.0)
            })
            .collect()
    }

    #[test]
    fn short_sums_add_left_to_right_from_zero() {
        let a = awkward(7);
        let plain = a.iter().fold(0.0, |acc, x| acc + x);
        assert_eq!(sum(&a).to_bits(), plain.to_bits());
    }

    #[test]
    fn block_sums_use_eight_accumulators_then_the_remainder() {
        let a = awkward(84);
        let mut r = [0.0f64; 8];
        for (i, x) in a[..80].iter().enumerate() {
            r[i % 8] += x;
        }
        let mut expected = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
        for x in &a[80..] {
            expected += x;
        }
        assert_eq!(sum(&a).to_bits(), expected.to_bits());
        // and that order does differ from a plain loop on these values
        let plain = a.iter().fold(0.0, |acc, x| acc + x);
        assert_ne!(sum(&a).to_bits(), plain.to_bits());
    }

    #[test]
    fn long_sums_split_at_a_multiple_of_eight() {
        let a = awkward(300);
        // 300 / 2 = 150, rounded down to 144
        assert_eq!(
            sum(&a).to_bits(),
            (sum(&a[..144]) + sum(&a[144..])).to_bits()
        );
    }

    #[test]
    fn sum_of_squares_rounds_each_square() {
        let a = awkward(84);
        let squares: Vec<f64> = a.iter().map(|x| x * x).collect();
        assert_eq!(sum_of_squares(&a).to_bits(), sum(&squares).to_bits());
    }

    #[test]
    fn norm_rounds_fused_by_default_or_unfused_when_asked() {
        let a = [0.1, 0.7, -0.3];
        let fused = (-0.3f64)
            .mul_add(-0.3, 0.7f64.mul_add(0.7, 0.1 * 0.1))
            .sqrt();
        let unfused = (0.1f64 * 0.1 + 0.7 * 0.7 + (-0.3) * (-0.3)).sqrt();
        // nothing in this test binary sets the mode
        assert_eq!(norm_rounding(), NormRounding::Fused);
        assert_eq!(norm(&a).to_bits(), fused.to_bits());
        assert_eq!(
            norm_with(&a, NormRounding::Fused).to_bits(),
            fused.to_bits()
        );
        assert_eq!(
            norm_with(&a, NormRounding::Unfused).to_bits(),
            unfused.to_bits()
        );
        // vectors where the two differ exist, or the mode would not matter
        let differ = (0..1000).any(|i| {
            let v = [(i as f64 * 0.37).sin(), (i as f64 * 0.91).cos()];
            let f = v[1].mul_add(v[1], v[0] * v[0]);
            let u = v[0] * v[0] + v[1] * v[1];
            f.to_bits() != u.to_bits()
        });
        assert!(differ);
        assert_eq!("unfused".parse(), Ok(NormRounding::Unfused));
        assert!("other".parse::<NormRounding>().is_err());
        assert_eq!(norm(&[3.0, 4.0]), 5.0);
    }

    #[test]
    fn clip_keeps_nan() {
        assert!(clip(f64::NAN, -1.0, 1.0).is_nan());
        assert_eq!(clip(-3.0, -1.0, 1.0), -1.0);
        assert_eq!(clip(0.25, -1.0, 1.0), 0.25);
    }
}
