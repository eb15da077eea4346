//! An f32 matrix product for the small networks' shapes, on AVX-512: register tiles of six
//! rows by up to 64 columns, the depth in blocks of 64 so that a block of B stays in L1, and
//! no packing of A (its elements are broadcast where they lie, whatever the strides).
//!
//! matrixmultiply packs both operands of every product into panels first. On these shapes
//! (a few hundred rows, 64 or 200 columns) that copy cost a quarter of a model step, and its
//! kernel reached 10-17 GMAC/s against this one's 21-27 on the same core
//! (docs/bench-kernels.md).

use std::arch::x86_64::*;

const MR: usize = 6;
const KC: usize = 64;

/// `C[rows x NB*16] (=|+=) A[rows x kc] B[kc x NB*16]`; the last vector of each row is
/// masked by `mask`.
///
/// # Safety
/// AVX-512F; every element addressed lies inside its allocation.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn tile<const NB: usize, const ROWS: usize>(
    kc: usize,
    a: *const f32,
    rsa: usize,
    csa: usize,
    b: *const f32,
    ldb: usize,
    c: *mut f32,
    ldc: usize,
    load_c: bool,
    mask: __mmask16,
) {
    let lane_mask = |q: usize| if q + 1 == NB { mask } else { 0xffff };
    // SAFETY: the caller's contract
    unsafe {
        let mut acc = [[_mm512_setzero_ps(); NB]; ROWS];
        if load_c {
            for (r, row) in acc.iter_mut().enumerate() {
                for (q, v) in row.iter_mut().enumerate() {
                    *v = _mm512_maskz_loadu_ps(lane_mask(q), c.add(r * ldc + q * 16));
                }
            }
        }
        for p in 0..kc {
            let brow = b.add(p * ldb);
            let mut bv = [_mm512_setzero_ps(); NB];
            for (q, v) in bv.iter_mut().enumerate() {
                *v = _mm512_maskz_loadu_ps(lane_mask(q), brow.add(q * 16));
            }
            for (r, row) in acc.iter_mut().enumerate() {
                let av = _mm512_set1_ps(*a.add(r * rsa + p * csa));
                for (v, &bq) in row.iter_mut().zip(&bv) {
                    *v = _mm512_fmadd_ps(av, bq, *v);
                }
            }
        }
        for (r, row) in acc.iter().enumerate() {
            for (q, &v) in row.iter().enumerate() {
                _mm512_mask_storeu_ps(c.add(r * ldc + q * 16), lane_mask(q), v);
            }
        }
    }
}

/// `C = A B` (or `C += A B` with `accumulate`), `C` row-major `m x n` with row stride `ldc`,
/// `B` row-major with row stride `ldb`, `A` with any strides.
///
/// # Safety
/// The CPU has AVX-512F; every element addressed lies inside its allocation.
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn gemm(
    m: usize,
    k: usize,
    n: usize,
    a: *const f32,
    rsa: usize,
    csa: usize,
    b: *const f32,
    ldb: usize,
    accumulate: bool,
    c: *mut f32,
    ldc: usize,
) {
    let nvec = n.div_ceil(16);
    let rem = n % 16;
    let last_mask: __mmask16 = if rem == 0 {
        0xffff
    } else {
        ((1u32 << rem) - 1) as __mmask16
    };
    if k == 0 {
        if !accumulate {
            for i in 0..m {
                // SAFETY: row i of C lies inside it
                unsafe { std::ptr::write_bytes(c.add(i * ldc), 0, n) };
            }
        }
        return;
    }
    let mut p0 = 0;
    while p0 < k {
        let kc = KC.min(k - p0);
        let load_c = accumulate || p0 > 0;
        // SAFETY: offsets within the operands by the caller's contract
        unsafe {
            let ap = a.add(p0 * csa);
            let bp = b.add(p0 * ldb);
            let mut jv = 0;
            while jv < nvec {
                let nb = (nvec - jv).min(4);
                let mask = if jv + nb == nvec { last_mask } else { 0xffff };
                let bj = bp.add(jv * 16);
                let mut i = 0;
                macro_rules! run {
                    ($rows:literal) => {{
                        let (ai, ci) = (ap.add(i * rsa), c.add(i * ldc + jv * 16));
                        match nb {
                            4 => tile::<4, $rows>(kc, ai, rsa, csa, bj, ldb, ci, ldc, load_c, mask),
                            3 => tile::<3, $rows>(kc, ai, rsa, csa, bj, ldb, ci, ldc, load_c, mask),
                            2 => tile::<2, $rows>(kc, ai, rsa, csa, bj, ldb, ci, ldc, load_c, mask),
                            _ => tile::<1, $rows>(kc, ai, rsa, csa, bj, ldb, ci, ldc, load_c, mask),
                        }
                    }};
                }
                while i + MR <= m {
                    run!(6);
                    i += MR;
                }
                while i < m {
                    run!(1);
                    i += 1;
                }
                jv += nb;
            }
        }
        p0 += kc;
    }
}
