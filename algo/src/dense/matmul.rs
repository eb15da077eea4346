//! The strided matrix product every kernel goes through: [`gemm`] on [`View`]s, the choice of
//! backend for a shape (the AVX-512 tiles, `gemm`'s narrow kernels, matrixmultiply), and the
//! recording of products that `learner-bench` replays.
//!
//! One entry point with its shape checks in one file, so that the backends' unsafe strided
//! calls are reached only through bounds checked here, and so that recording sees every
//! product the networks compute.

#[cfg(target_arch = "x86_64")]
use super::avx512;
use super::float::Real;

/// Without AVX-512, below this many output columns a product goes to `gemm`'s kernels:
/// matrixmultiply pads the columns to its register tile and packs B for them, which made a
/// `[256, 200] x [200, 11]` product 2-4x and a matrix-vector product 10x slower than `gemm`.
pub(super) const NARROW: usize = 16;

thread_local! {
    /// B transposed into row-major order for [`tiled_gemm`], reused.
    static B_ROWS: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// The AVX-512 tiles ([`avx512`]) where they apply: alpha 1, beta 0 or 1, C row-major, B
/// row-major or transposed (copied into rows first: a few percent of the product). False
/// where they do not apply, for the caller to fall back.
///
/// # Safety
/// As [`Real::gemm_raw`].
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn tiled_gemm(
    m: usize,
    k: usize,
    n: usize,
    alpha: f32,
    a: *const f32,
    rsa: isize,
    csa: isize,
    b: *const f32,
    rsb: isize,
    csb: isize,
    beta: f32,
    c: *mut f32,
    rsc: isize,
    csc: isize,
) -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        let plain = alpha == 1.0 && (beta == 0.0 || beta == 1.0) && csc == 1 && rsc >= n as isize;
        if !plain || rsa < 0 || csa < 0 || !std::arch::is_x86_feature_detected!("avx512f") {
            return false;
        }
        let (rsa, csa, ldc, accumulate) = (rsa as usize, csa as usize, rsc as usize, beta == 1.0);
        if csb == 1 && rsb >= n as isize {
            // SAFETY: the caller's contract; the feature is present
            unsafe { avx512::gemm(m, k, n, a, rsa, csa, b, rsb as usize, accumulate, c, ldc) };
            return true;
        }
        if rsb < 0 || csb < 0 {
            return false;
        }
        B_ROWS.with(|rows| {
            let mut rows = rows.borrow_mut();
            rows.clear();
            rows.reserve(k * n);
            for p in 0..k {
                // SAFETY: element (p, j) of B is addressed by the caller's strides
                rows.extend(
                    (0..n).map(|j| unsafe { *b.offset(p as isize * rsb + j as isize * csb) }),
                );
            }
            // SAFETY: as above, with B now row-major in `rows`
            unsafe { avx512::gemm(m, k, n, a, rsa, csa, rows.as_ptr(), n, accumulate, c, ldc) };
        });
        true
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (m, k, n, alpha, a, rsa, csa, b, rsb, csb, beta, c, rsc, csc);
        false
    }
}

/// `C = alpha A B + beta C` through the `gemm` crate (whose own alpha scales C and beta AB).
///
/// # Safety
/// As [`Real::gemm_raw`].
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn narrow_gemm<T: 'static + Copy + PartialEq + Default>(
    m: usize,
    k: usize,
    n: usize,
    alpha: T,
    a: *const T,
    rsa: isize,
    csa: isize,
    b: *const T,
    rsb: isize,
    csb: isize,
    beta: T,
    c: *mut T,
    rsc: isize,
    csc: isize,
) {
    let read_dst = beta != T::default();
    // SAFETY: the caller's contract; gemm takes (column, row) strides
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            c,
            csc,
            rsc,
            read_dst,
            a,
            csa,
            rsa,
            b,
            csb,
            rsb,
            beta,
            alpha,
            false,
            false,
            false,
            gemm::Parallelism::None,
        )
    }
}

/// A `rows x cols` matrix read from `data` with element `(i, j)` at `i * rs + j * cs`: a
/// row-major block, or its transpose by swapping the strides.
#[derive(Clone, Copy)]
pub struct View<'a, T> {
    pub data: &'a [T],
    pub rows: usize,
    pub cols: usize,
    pub rs: usize,
    pub cs: usize,
}

impl<'a, T> View<'a, T> {
    /// Row-major `rows x cols`.
    pub fn rows(data: &'a [T], rows: usize, cols: usize) -> Self {
        View {
            data,
            rows,
            cols,
            rs: cols,
            cs: 1,
        }
    }

    /// The transpose of the row-major `rows x cols` block `data`: a `cols x rows` view.
    pub fn transposed(data: &'a [T], rows: usize, cols: usize) -> Self {
        View {
            data,
            rows: cols,
            cols: rows,
            rs: 1,
            cs: cols,
        }
    }

    fn fits(&self) -> bool {
        self.rows == 0
            || self.cols == 0
            || (self.rows - 1) * self.rs + (self.cols - 1) * self.cs < self.data.len()
    }
}

/// One product a kernel ran: its shape and strides, for the benchmark's gemm-only bound.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct GemmCall {
    pub m: usize,
    pub k: usize,
    pub n: usize,
    pub a_strides: (usize, usize),
    pub b_strides: (usize, usize),
    pub accumulate: bool,
}

thread_local! {
    static RECORDING: std::cell::RefCell<Option<Vec<GemmCall>>> =
        const { std::cell::RefCell::new(None) };
}

/// Runs `f` and returns, with its result, every product [`gemm`] computed on this thread
/// meanwhile: what `learner-bench` replays to time the arithmetic alone.
pub fn record_gemms<R>(f: impl FnOnce() -> R) -> (R, Vec<GemmCall>) {
    RECORDING.with(|r| *r.borrow_mut() = Some(Vec::new()));
    let out = f();
    let calls = RECORDING
        .with(|r| r.borrow_mut().take())
        .unwrap_or_default();
    (out, calls)
}

/// Buffers for replaying recorded products in f32 with nothing else around them.
#[derive(Debug)]
pub struct GemmReplay {
    calls: Vec<GemmCall>,
    a: Vec<f32>,
    b: Vec<f32>,
    c: Vec<f32>,
}

impl GemmReplay {
    pub fn new(calls: Vec<GemmCall>) -> Self {
        let extent = |rows: usize, cols: usize, (rs, cs): (usize, usize)| {
            if rows == 0 || cols == 0 {
                0
            } else {
                (rows - 1) * rs + (cols - 1) * cs + 1
            }
        };
        let (mut na, mut nb, mut nc) = (0, 0, 0);
        for g in &calls {
            na = na.max(extent(g.m, g.k, g.a_strides));
            nb = nb.max(extent(g.k, g.n, g.b_strides));
            nc = nc.max(g.m * g.n);
        }
        let fill = |len: usize| (0..len).map(|i| ((i % 97) as f32) * 0.01 - 0.4).collect();
        GemmReplay {
            calls,
            a: fill(na),
            b: fill(nb),
            c: vec![0.0; nc],
        }
    }

    /// Multiply-adds of one replay.
    pub fn macs(&self) -> usize {
        self.calls.iter().map(|g| g.m * g.k * g.n).sum()
    }

    pub fn calls(&self) -> &[GemmCall] {
        &self.calls
    }

    /// Every recorded product once.
    pub fn run(&mut self) {
        for g in &self.calls {
            let view = |data, rows, cols, (rs, cs): (usize, usize)| View {
                data,
                rows,
                cols,
                rs,
                cs,
            };
            gemm(
                1.0,
                view(&self.a, g.m, g.k, g.a_strides),
                view(&self.b, g.k, g.n, g.b_strides),
                if g.accumulate { 1.0 } else { 0.0 },
                &mut self.c,
            );
        }
    }
}

/// `C = alpha A B + beta C`, `C` row-major `[A.rows, B.cols]` in the first elements of `c`.
/// Panics if a view reaches outside its slice or the shapes disagree (a bug, never data).
pub fn gemm<T: Real>(alpha: T, a: View<'_, T>, b: View<'_, T>, beta: T, c: &mut [T]) {
    let (m, k, n) = (a.rows, a.cols, b.cols);
    assert!(
        b.rows == k && a.fits() && b.fits() && c.len() >= m * n,
        "gemm shapes: [{m}, {k}] x [{}, {n}] into {}",
        b.rows,
        c.len()
    );
    if m == 0 || n == 0 {
        return;
    }
    RECORDING.with(|r| {
        if let Some(calls) = r.borrow_mut().as_mut() {
            calls.push(GemmCall {
                m,
                k,
                n,
                a_strides: (a.rs, a.cs),
                b_strides: (b.rs, b.cs),
                accumulate: beta != T::ZERO,
            });
        }
    });
    // SAFETY: `fits` and the length check above bound every element the strides address
    unsafe {
        T::gemm_raw(
            m,
            k,
            n,
            alpha,
            a.data.as_ptr(),
            a.rs as isize,
            a.cs as isize,
            b.data.as_ptr(),
            b.rs as isize,
            b.cs as isize,
            beta,
            c.as_mut_ptr(),
            n as isize,
            1,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gemm_views_transpose_without_copying() {
        let a: Vec<f64> = (0..6).map(|v| v as f64).collect(); // [2, 3]
        let b: Vec<f64> = (0..6).map(|v| (v * v) as f64).collect(); // [2, 3]
        let mut c = vec![0.0; 4];
        // A B^T: [2, 3] x [3, 2]
        gemm(
            1.0,
            View::rows(&a, 2, 3),
            View::transposed(&b, 2, 3),
            0.0,
            &mut c,
        );
        let want = [
            0.0 * 0.0 + 1.0 * 1.0 + 2.0 * 4.0,
            0.0 * 9.0 + 1.0 * 16.0 + 2.0 * 25.0,
            3.0 * 0.0 + 4.0 * 1.0 + 5.0 * 4.0,
            3.0 * 9.0 + 4.0 * 16.0 + 5.0 * 25.0,
        ];
        assert_eq!(c, want);
    }

    #[test]
    fn every_f32_product_path_matches_f64_arithmetic() {
        // shapes through each path: narrow outputs, the AVX-512 tiles with partial row,
        // column and depth blocks, transposed and strided operands, accumulation
        let shapes = [
            (7, 5, 3),
            (13, 70, 11),
            (256, 11, 64),
            (37, 130, 200),
            (6, 64, 16),
            (1, 200, 17),
            (19, 1, 33),
            (64, 0, 20),
        ];
        for &(m, k, n) in &shapes {
            let a: Vec<f32> = (0..m * k)
                .map(|i| ((i * 7 % 23) as f32) * 0.1 - 1.0)
                .collect();
            let b: Vec<f32> = (0..k * n)
                .map(|i| ((i * 5 % 19) as f32) * 0.1 - 0.9)
                .collect();
            for (at, bt, acc) in [
                (false, false, false),
                (true, false, true),
                (false, true, false),
                (true, true, true),
            ] {
                let av = if at {
                    View::transposed(&a, k, m)
                } else {
                    View::rows(&a, m, k)
                };
                let bv = if bt {
                    View::transposed(&b, n, k)
                } else {
                    View::rows(&b, k, n)
                };
                let c0: Vec<f32> = (0..m * n).map(|i| (i % 5) as f32 * 0.25).collect();
                let mut c = c0.clone();
                gemm(1.0f32, av, bv, if acc { 1.0 } else { 0.0 }, &mut c);
                for i in 0..m {
                    for j in 0..n {
                        let mut want = if acc { c0[i * n + j] as f64 } else { 0.0 };
                        for p in 0..k {
                            let x = a[if at { p * m + i } else { i * k + p }] as f64;
                            let y = b[if bt { j * k + p } else { p * n + j }] as f64;
                            want += x * y;
                        }
                        let got = c[i * n + j] as f64;
                        assert!(
                            (got - want).abs() < 1e-4 * (1.0 + want.abs()),
                            "[{m}, {k}] x [{k}, {n}] at={at} bt={bt} acc={acc} ({i}, {j}): {got} vs {want}"
                        );
                    }
                }
            }
        }
    }
}
