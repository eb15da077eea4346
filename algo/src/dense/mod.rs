//! The small networks' training kernels: MLPs on contiguous buffers, forward and backward by
//! hand over a blocked matrix product, with every buffer allocated once and reused.
//!
//! The value function and the dynamics model train thousands of Adam steps per batch on
//! minibatches of a few hundred rows. At that size an autodiff framework's per-op bookkeeping
//! (a graph node, a fresh tensor and an allocation per op) costs more than the arithmetic, so
//! their losses are written out here as forward passes that keep what the backward pass needs
//! ([`Tape`]) and backward passes that accumulate parameter gradients into a flat vector.
//! Products run on `matrixmultiply`'s gemm (the kernel nalgebra uses), strided so that no
//! transpose is ever materialized.
//!
//! Everything is generic over [`Real`] (f32 for training, f64 for the tests that compare the
//! hand-written gradients with finite differences in exact arithmetic).
//!
//! Parameter layout of one MLP, flat: `W_0 [in, out]` row-major, `b_0`, `W_1`, `b_1`, ... The
//! order is that of `Mlp::vars`, so an optimizer's per-tensor state maps one to one.

use std::ops::Range;

#[cfg(target_arch = "x86_64")]
mod avx512;

use crate::nets::{Activation, MlpWeights};
use crate::ops::tanh_f32;

/// A float the kernels run on.
pub trait Real:
    Copy
    + Default
    + Send
    + Sync
    + PartialOrd
    + std::fmt::Debug
    + std::ops::Add<Output = Self>
    + std::ops::Sub<Output = Self>
    + std::ops::Mul<Output = Self>
    + std::ops::Div<Output = Self>
    + std::ops::Neg<Output = Self>
    + std::ops::AddAssign
    + std::ops::SubAssign
    + std::ops::MulAssign
    + 'static
{
    const ZERO: Self;
    const ONE: Self;
    fn from_f64(x: f64) -> Self;
    fn to_f64(self) -> f64;
    /// The same tanh the candle path uses for this type (a rational approximation for f32,
    /// libm's for f64).
    fn tanh(self) -> Self;
    fn exp(self) -> Self;
    fn is_finite(self) -> bool;
    /// [`Real::tanh`] of every element, in place.
    fn tanh_slice(v: &mut [Self]) {
        v.iter_mut().for_each(|x| *x = x.tanh());
    }

    /// `C = alpha A B + beta C` on raw strided views; see [`gemm`] for the checked wrapper.
    ///
    /// # Safety
    /// Every element the strides address must lie inside its allocation.
    #[allow(clippy::too_many_arguments)]
    unsafe fn gemm_raw(
        m: usize,
        k: usize,
        n: usize,
        alpha: Self,
        a: *const Self,
        rsa: isize,
        csa: isize,
        b: *const Self,
        rsb: isize,
        csb: isize,
        beta: Self,
        c: *mut Self,
        rsc: isize,
        csc: isize,
    );
}

/// Without AVX-512, below this many output columns a product goes to `gemm`'s kernels:
/// matrixmultiply pads the columns to its register tile and packs B for them, which made a
/// `[256, 200] x [200, 11]` product 2-4x and a matrix-vector product 10x slower than `gemm`.
const NARROW: usize = 16;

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
unsafe fn tiled_gemm(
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
unsafe fn narrow_gemm<T: 'static + Copy + PartialEq + Default>(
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

/// The rational f32 tanh over a slice, vectorized as wide as the CPU allows: the crate is
/// built for the x86-64 baseline (SSE2), where the approximation's division made tanh a third
/// of a value step; AVX2 and AVX-512 code paths are chosen at run time.
fn tanh_slice_f32(v: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU supports the feature the function is compiled for
            return unsafe { tanh_slice_avx512(v) };
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: as above
            return unsafe { tanh_slice_avx2(v) };
        }
    }
    v.iter_mut().for_each(|x| *x = tanh_f32(*x));
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn tanh_slice_avx512(v: &mut [f32]) {
    v.iter_mut().for_each(|x| *x = tanh_f32(*x));
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn tanh_slice_avx2(v: &mut [f32]) {
    v.iter_mut().for_each(|x| *x = tanh_f32(*x));
}

impl Real for f32 {
    const ZERO: Self = 0.0;
    const ONE: Self = 1.0;
    #[inline]
    fn from_f64(x: f64) -> Self {
        x as f32
    }
    #[inline]
    fn to_f64(self) -> f64 {
        self as f64
    }
    #[inline]
    fn tanh(self) -> Self {
        tanh_f32(self)
    }
    #[inline]
    fn exp(self) -> Self {
        f32::exp(self)
    }
    fn tanh_slice(v: &mut [Self]) {
        tanh_slice_f32(v)
    }
    #[inline]
    fn is_finite(self) -> bool {
        f32::is_finite(self)
    }
    unsafe fn gemm_raw(
        m: usize,
        k: usize,
        n: usize,
        alpha: Self,
        a: *const Self,
        rsa: isize,
        csa: isize,
        b: *const Self,
        rsb: isize,
        csb: isize,
        beta: Self,
        c: *mut Self,
        rsc: isize,
        csc: isize,
    ) {
        // SAFETY: forwarded from the caller's contract
        unsafe {
            if tiled_gemm(m, k, n, alpha, a, rsa, csa, b, rsb, csb, beta, c, rsc, csc) {
                return;
            }
            if n < NARROW {
                narrow_gemm(m, k, n, alpha, a, rsa, csa, b, rsb, csb, beta, c, rsc, csc)
            } else {
                matrixmultiply::sgemm(m, k, n, alpha, a, rsa, csa, b, rsb, csb, beta, c, rsc, csc)
            }
        }
    }
}

impl Real for f64 {
    const ZERO: Self = 0.0;
    const ONE: Self = 1.0;
    #[inline]
    fn from_f64(x: f64) -> Self {
        x
    }
    #[inline]
    fn to_f64(self) -> f64 {
        self
    }
    #[inline]
    fn tanh(self) -> Self {
        f64::tanh(self)
    }
    #[inline]
    fn exp(self) -> Self {
        f64::exp(self)
    }
    #[inline]
    fn is_finite(self) -> bool {
        f64::is_finite(self)
    }
    unsafe fn gemm_raw(
        m: usize,
        k: usize,
        n: usize,
        alpha: Self,
        a: *const Self,
        rsa: isize,
        csa: isize,
        b: *const Self,
        rsb: isize,
        csb: isize,
        beta: Self,
        c: *mut Self,
        rsc: isize,
        csc: isize,
    ) {
        // SAFETY: forwarded from the caller's contract
        unsafe {
            if n < NARROW {
                narrow_gemm(m, k, n, alpha, a, rsa, csa, b, rsb, csb, beta, c, rsc, csc)
            } else {
                matrixmultiply::dgemm(m, k, n, alpha, a, rsa, csa, b, rsb, csb, beta, c, rsc, csc)
            }
        }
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

/// The shape of an MLP `sizes[0] -> ... -> sizes[L]` and where each tensor sits in its flat
/// parameter vector.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MlpShape {
    sizes: Vec<usize>,
    activation: Activation,
    /// Start of W_l; b_l follows it.
    offsets: Vec<usize>,
    len: usize,
}

impl MlpShape {
    /// `sizes` has at least two entries, none zero (checked by every caller's config).
    pub fn new(sizes: &[usize], activation: Activation) -> Self {
        assert!(
            sizes.len() >= 2 && !sizes.contains(&0),
            "bad layer sizes {sizes:?}"
        );
        let mut offsets = Vec::with_capacity(sizes.len() - 1);
        let mut len = 0;
        for w in sizes.windows(2) {
            offsets.push(len);
            len += w[0] * w[1] + w[1];
        }
        MlpShape {
            sizes: sizes.to_vec(),
            activation,
            offsets,
            len,
        }
    }

    pub fn sizes(&self) -> &[usize] {
        &self.sizes
    }
    pub fn activation(&self) -> Activation {
        self.activation
    }
    pub fn layers(&self) -> usize {
        self.sizes.len() - 1
    }
    pub fn input_dim(&self) -> usize {
        self.sizes[0]
    }
    pub fn output_dim(&self) -> usize {
        self.sizes[self.sizes.len() - 1]
    }
    /// Number of parameters.
    pub fn len(&self) -> usize {
        self.len
    }
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
    pub fn weight(&self, l: usize) -> Range<usize> {
        let s = self.offsets[l];
        s..s + self.sizes[l] * self.sizes[l + 1]
    }
    pub fn bias(&self, l: usize) -> Range<usize> {
        let s = self.offsets[l] + self.sizes[l] * self.sizes[l + 1];
        s..s + self.sizes[l + 1]
    }
    /// Lengths of W_0, b_0, W_1, b_1, ...: the tensors an optimizer keeps state for.
    pub fn tensor_lens(&self) -> impl Iterator<Item = usize> + '_ {
        self.sizes.windows(2).flat_map(|w| [w[0] * w[1], w[1]])
    }

    /// The flat parameters of `w` (which must have this shape).
    pub fn flatten(&self, w: &MlpWeights) -> Vec<f32> {
        let mut p = Vec::with_capacity(self.len);
        for (wl, bl) in w.weights.iter().zip(&w.biases) {
            p.extend_from_slice(wl);
            p.extend_from_slice(bl);
        }
        debug_assert_eq!(p.len(), self.len);
        p
    }

    /// The plain per-layer form of `params`.
    pub fn unflatten(&self, params: &[f32]) -> MlpWeights {
        MlpWeights {
            sizes: self.sizes.clone(),
            activation: self.activation,
            weights: (0..self.layers())
                .map(|l| params[self.weight(l)].to_vec())
                .collect(),
            biases: (0..self.layers())
                .map(|l| params[self.bias(l)].to_vec())
                .collect(),
        }
    }

    /// The forward pass of `rows` inputs `x` (`rows x input_dim`), keeping what
    /// [`MlpShape::backward`] needs in `tape`; the output is `tape.output()`.
    pub fn forward<T: Real>(&self, params: &[T], x: &[T], rows: usize, tape: &mut Tape<T>) {
        debug_assert_eq!(params.len(), self.len);
        assert!(
            x.len() >= rows * self.input_dim(),
            "forward input too short"
        );
        tape.prepare(self, rows);
        let last = self.layers() - 1;
        for l in 0..self.layers() {
            let (i, o) = (self.sizes[l], self.sizes[l + 1]);
            let (before, rest) = tape.outs.split_at_mut(l);
            let input: &[T] = if l == 0 { x } else { &before[l - 1] };
            let out = &mut rest[0][..rows * o];
            let b = &params[self.bias(l)];
            for row in out.chunks_exact_mut(o) {
                row.copy_from_slice(b);
            }
            gemm(
                T::ONE,
                View::rows(&input[..rows * i], rows, i),
                View::rows(&params[self.weight(l)], i, o),
                T::ONE,
                out,
            );
            if l < last {
                match self.activation {
                    Activation::Tanh => T::tanh_slice(out),
                    // a select, not a conditional store, so that it vectorizes; written so
                    // that NaN propagates (a max would turn it into 0)
                    Activation::Relu => out
                        .iter_mut()
                        .for_each(|v| *v = if *v < T::ZERO { T::ZERO } else { *v }),
                    Activation::Square => {
                        let pre = &mut tape.pre[l][..rows * o];
                        pre.copy_from_slice(out);
                        out.iter_mut().for_each(|v| *v = *v * *v);
                    }
                }
            }
        }
        tape.rows = rows;
        tape.out_dim = self.output_dim();
    }

    /// The backward pass of the last [`MlpShape::forward`] on `x`: for `g_out` (`rows x
    /// output_dim`, the gradient of a loss with respect to the output), adds the parameter
    /// gradient to `grads` (when given) and writes the input gradient to `g_x` (when given).
    pub fn backward<T: Real>(
        &self,
        params: &[T],
        x: &[T],
        tape: &mut Tape<T>,
        g_out: &[T],
        grads: Option<&mut [T]>,
        g_x: Option<&mut [T]>,
    ) {
        self.backward_with(params, None, x, tape, g_out, grads, g_x)
    }

    /// Every W_l transposed (`[out, in]` row-major, at W_l's offsets) into `out`: what
    /// [`MlpShape::backward_with`] multiplies by, computed once for several backward passes
    /// through the same parameters.
    pub fn transpose_weights<T: Real>(&self, params: &[T], out: &mut Vec<T>) {
        ensure_len(out, self.len);
        for l in 0..self.layers() {
            let (i, o) = (self.sizes[l], self.sizes[l + 1]);
            let w = &params[self.weight(l)];
            let t = &mut out[self.weight(l)];
            for (r, row) in w.chunks_exact(o).enumerate() {
                for (c, &v) in row.iter().enumerate() {
                    t[c * i + r] = v;
                }
            }
        }
    }

    /// [`MlpShape::backward`], with the weights' transposes from
    /// [`MlpShape::transpose_weights`] when given (else each product transposes its own).
    #[allow(clippy::too_many_arguments)]
    pub fn backward_with<T: Real>(
        &self,
        params: &[T],
        transposed: Option<&[T]>,
        x: &[T],
        tape: &mut Tape<T>,
        g_out: &[T],
        mut grads: Option<&mut [T]>,
        g_x: Option<&mut [T]>,
    ) {
        let rows = tape.rows;
        let layers = self.layers();
        assert!(
            g_out.len() >= rows * self.output_dim(),
            "gradient too short"
        );
        let Tape {
            outs, pre, ga, gb, ..
        } = tape;
        // ga holds the gradient of layer l's pre-activation output, gb the next one down
        ga[..rows * self.output_dim()].copy_from_slice(&g_out[..rows * self.output_dim()]);
        let mut g_x = g_x;
        for l in (0..layers).rev() {
            let (i, o) = (self.sizes[l], self.sizes[l + 1]);
            let g = &ga[..rows * o];
            let input: &[T] = if l == 0 {
                &x[..rows * i]
            } else {
                &outs[l - 1][..rows * i]
            };
            if let Some(grads) = grads.as_deref_mut() {
                // dW += input^T g, db += column sums of g
                gemm(
                    T::ONE,
                    View::transposed(input, rows, i),
                    View::rows(g, rows, o),
                    T::ONE,
                    &mut grads[self.weight(l)],
                );
                let db = &mut grads[self.bias(l)];
                for row in g.chunks_exact(o) {
                    for (d, &v) in db.iter_mut().zip(row) {
                        *d += v;
                    }
                }
            }
            let want_input = l > 0 || g_x.is_some();
            if !want_input {
                break;
            }
            // g W^T: the gradient of the layer's input
            let target: &mut [T] = if l == 0 {
                g_x.as_deref_mut().expect("checked above")
            } else {
                &mut gb[..rows * i]
            };
            let wt = match transposed {
                Some(t) => View::rows(&t[self.weight(l)], o, i),
                None => View::transposed(&params[self.weight(l)], i, o),
            };
            gemm(T::ONE, View::rows(g, rows, o), wt, T::ZERO, target);
            if l > 0 {
                let gi = &mut gb[..rows * i];
                let saved = match self.activation {
                    Activation::Square => &pre[l - 1][..rows * i],
                    _ => &outs[l - 1][..rows * i],
                };
                act_grad(self.activation, gi, saved);
                std::mem::swap(ga, gb);
            }
        }
    }
}

/// An MLP's shape and its flat f32 parameters: how the value function and the dynamics model
/// hold their networks.
#[derive(Debug, Clone, PartialEq)]
pub struct DenseMlp {
    pub shape: MlpShape,
    pub params: Vec<f32>,
}

impl DenseMlp {
    /// Orthogonal init with gain sqrt(2) on hidden layers and `output_gain` on the last, zero
    /// biases: the same values, from the same random stream, as [`crate::nets::Mlp::new`].
    pub fn new(
        sizes: &[usize],
        activation: Activation,
        output_gain: f64,
        rng: &mut impl rand::Rng,
    ) -> crate::Result<Self> {
        Ok(Self::from_weights(&crate::nets::Mlp::init_weights(
            sizes,
            activation,
            output_gain,
            rng,
        )?))
    }

    /// The flat form of checked plain weights.
    pub fn from_weights(w: &MlpWeights) -> Self {
        let shape = MlpShape::new(&w.sizes, w.activation);
        let params = shape.flatten(w);
        DenseMlp { shape, params }
    }

    pub fn to_weights(&self) -> MlpWeights {
        self.shape.unflatten(&self.params)
    }

    /// The parameters as constant candle tensors in `dtype`: the form the learner's graphs use.
    pub fn to_params(&self, dtype: candle_core::DType) -> crate::Result<crate::nets::MlpParams> {
        use candle_core::Tensor;
        let dev = &crate::nets::DEVICE;
        let layers = (0..self.shape.layers())
            .map(|l| {
                let (i, o) = (self.shape.sizes[l], self.shape.sizes[l + 1]);
                let w = Tensor::from_slice(&self.params[self.shape.weight(l)], (i, o), dev)?
                    .to_dtype(dtype)?;
                let b = Tensor::from_slice(&self.params[self.shape.bias(l)], o, dev)?
                    .to_dtype(dtype)?;
                Ok((w, b))
            })
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(crate::nets::MlpParams {
            activation: self.shape.activation,
            layers,
        })
    }

    pub fn sizes(&self) -> &[usize] {
        self.shape.sizes()
    }
    pub fn input_dim(&self) -> usize {
        self.shape.input_dim()
    }
    pub fn output_dim(&self) -> usize {
        self.shape.output_dim()
    }
}

/// `g *= act'(.)`, with the derivative taken from the saved output (tanh, relu) or the
/// pre-activation (square).
fn act_grad<T: Real>(act: Activation, g: &mut [T], saved: &[T]) {
    let two = T::ONE + T::ONE;
    match act {
        Activation::Tanh => g
            .iter_mut()
            .zip(saved)
            .for_each(|(g, &h)| *g *= T::ONE - h * h),
        Activation::Relu => g
            .iter_mut()
            .zip(saved)
            .for_each(|(g, &h)| *g = if h <= T::ZERO { T::ZERO } else { *g }),
        Activation::Square => g.iter_mut().zip(saved).for_each(|(g, &z)| *g *= two * z),
    }
}

/// What a forward pass keeps for its backward pass, and the backward pass's scratch. Buffers
/// grow to the largest batch seen and are reused after that: steady-state steps allocate
/// nothing.
#[derive(Debug, Clone, Default)]
pub struct Tape<T> {
    rows: usize,
    out_dim: usize,
    /// The output of every layer (post-activation for hidden layers).
    outs: Vec<Vec<T>>,
    /// Square activation only: the pre-activation of each hidden layer.
    pre: Vec<Vec<T>>,
    ga: Vec<T>,
    gb: Vec<T>,
}

impl<T: Real> Tape<T> {
    pub fn new() -> Self {
        Tape {
            rows: 0,
            out_dim: 0,
            outs: Vec::new(),
            pre: Vec::new(),
            ga: Vec::new(),
            gb: Vec::new(),
        }
    }

    fn prepare(&mut self, shape: &MlpShape, rows: usize) {
        let layers = shape.layers();
        self.outs.resize_with(layers, Vec::new);
        self.pre.resize_with(layers, Vec::new);
        let grow = |v: &mut Vec<T>, len: usize| {
            if v.len() < len {
                v.resize(len, T::ZERO);
            }
        };
        for l in 0..layers {
            let o = shape.sizes[l + 1];
            grow(&mut self.outs[l], rows * o);
            if shape.activation == Activation::Square {
                grow(&mut self.pre[l], rows * o);
            }
        }
        let widest = shape.sizes.iter().copied().max().unwrap_or(0);
        grow(&mut self.ga, rows * widest);
        grow(&mut self.gb, rows * widest);
    }

    /// The last forward pass's output, `rows x output_dim`.
    pub fn output(&self) -> &[T] {
        &self.outs.last().expect("forward ran")[..self.rows * self.out_dim]
    }

    /// Rows of the last forward pass.
    pub fn rows(&self) -> usize {
        self.rows
    }
}

/// Grows `v` to at least `len` elements (never shrinks): scratch that stops allocating once
/// the largest batch has been seen.
pub(crate) fn ensure_len<T: Clone + Default>(v: &mut Vec<T>, len: usize) {
    if v.len() < len {
        v.resize(len, T::default());
    }
}

/// A row normalizer's statistics in the working precision: `clip((x - mean) * inv_std)`,
/// computed as the candle path's `FrozenNorm` computes it.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RowNorm<T> {
    pub enabled: bool,
    pub clip: T,
    pub mean: Vec<T>,
    pub std: Vec<T>,
    pub inv_std: Vec<T>,
}

impl<T: Real> RowNorm<T> {
    /// Refreshes from running statistics, reusing the buffers.
    pub fn set(&mut self, n: &crate::normalizer::RunningNorm) {
        self.enabled = n.enabled;
        self.clip = T::from_f64(n.clip);
        let d = n.dim();
        self.mean.clear();
        self.std.clear();
        self.inv_std.clear();
        for i in 0..d {
            let s = (n.var()[i] + crate::normalizer::VAR_EPS).sqrt();
            self.mean.push(T::from_f64(n.mean()[i]));
            self.std.push(T::from_f64(s));
            self.inv_std.push(T::from_f64(1.0 / s));
        }
    }

    pub fn from_running(n: &crate::normalizer::RunningNorm) -> Self {
        let mut r = RowNorm {
            enabled: false,
            clip: T::ZERO,
            mean: Vec::new(),
            std: Vec::new(),
            inv_std: Vec::new(),
        };
        r.set(n);
        r
    }

    pub fn dim(&self) -> usize {
        self.mean.len()
    }

    /// `clip((x - mean) * inv_std)` of one row into `out` (the identity when disabled).
    #[inline]
    pub fn normalize_row(&self, x: &[T], out: &mut [T]) {
        if !self.enabled {
            out.copy_from_slice(x);
            return;
        }
        for (((o, &xi), &m), &s) in out.iter_mut().zip(x).zip(&self.mean).zip(&self.inv_std) {
            let z = (xi - m) * s;
            *o = if z < -self.clip {
                -self.clip
            } else if z > self.clip {
                self.clip
            } else {
                z
            };
        }
    }

    /// Normalizes `rows` rows of `x` (`dim` columns) into `out`.
    pub fn normalize_rows(&self, x: &[T], out: &mut [T]) {
        let d = self.dim();
        for (xr, or) in x.chunks_exact(d).zip(out.chunks_exact_mut(d)) {
            self.normalize_row(xr, or);
        }
    }

    /// The derivative of [`RowNorm::normalize_row`] at its output `z`, times `g`, in place:
    /// `inv_std` where the clip is inactive, 0 where it clipped.
    #[inline]
    pub fn backward_row(&self, z: &[T], g: &mut [T]) {
        if !self.enabled {
            return;
        }
        for ((g, &z), &s) in g.iter_mut().zip(z).zip(&self.inv_std) {
            // |z| < clip exactly where the clamp was inactive
            *g = if z < self.clip && z > -self.clip {
                *g * s
            } else {
                T::ZERO
            };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn naive(x: &[f64], w: &[f64], b: &[f64], rows: usize, i: usize, o: usize) -> Vec<f64> {
        let mut y = vec![0.0; rows * o];
        for r in 0..rows {
            for j in 0..o {
                y[r * o + j] = b[j] + (0..i).map(|k| x[r * i + k] * w[k * o + j]).sum::<f64>();
            }
        }
        y
    }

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

    #[test]
    fn forward_matches_a_plain_loop_for_every_activation() {
        for act in [Activation::Tanh, Activation::Relu, Activation::Square] {
            let shape = MlpShape::new(&[3, 5, 2], act);
            let p: Vec<f64> = (0..shape.len()).map(|v| ((v as f64) * 0.7).sin()).collect();
            let x: Vec<f64> = (0..4 * 3).map(|v| ((v as f64) * 0.3).cos()).collect();
            let mut tape = Tape::new();
            shape.forward(&p, &x, 4, &mut tape);
            let mut h = naive(&x, &p[shape.weight(0)], &p[shape.bias(0)], 4, 3, 5);
            h.iter_mut().for_each(|v| {
                *v = match act {
                    Activation::Tanh => v.tanh(),
                    Activation::Relu => v.max(0.0),
                    Activation::Square => *v * *v,
                }
            });
            let y = naive(&h, &p[shape.weight(1)], &p[shape.bias(1)], 4, 5, 2);
            for (a, b) in tape.output().iter().zip(&y) {
                assert!((a - b).abs() < 1e-12, "{act:?}");
            }
            assert_eq!(tape.output().len(), 8);
        }
    }

    #[test]
    fn backward_matches_finite_differences() {
        for act in [Activation::Tanh, Activation::Relu, Activation::Square] {
            let shape = MlpShape::new(&[3, 6, 4, 2], act);
            let p: Vec<f64> = (0..shape.len())
                .map(|v| ((v as f64) * 0.77).sin() * 0.8)
                .collect();
            let rows = 5;
            let x: Vec<f64> = (0..rows * 3).map(|v| ((v as f64) * 0.31).cos()).collect();
            let gy: Vec<f64> = (0..rows * 2).map(|v| ((v as f64) * 1.3).sin()).collect();
            // loss = sum(gy * f(x))
            let loss = |p: &[f64], x: &[f64]| {
                let mut t = Tape::new();
                shape.forward(p, x, rows, &mut t);
                t.output().iter().zip(&gy).map(|(a, b)| a * b).sum::<f64>()
            };
            let mut tape = Tape::new();
            shape.forward(&p, &x, rows, &mut tape);
            let mut grads = vec![0.0; shape.len()];
            let mut gx = vec![0.0; rows * 3];
            shape.backward(&p, &x, &mut tape, &gy, Some(&mut grads), Some(&mut gx));
            let h = 1e-6;
            for i in 0..shape.len() {
                let (mut a, mut b) = (p.clone(), p.clone());
                a[i] += h;
                b[i] -= h;
                let fd = (loss(&a, &x) - loss(&b, &x)) / (2.0 * h);
                assert!(
                    (fd - grads[i]).abs() < 1e-6,
                    "{act:?} param {i}: {fd} vs {}",
                    grads[i]
                );
            }
            for i in 0..x.len() {
                let (mut a, mut b) = (x.clone(), x.clone());
                a[i] += h;
                b[i] -= h;
                let fd = (loss(&p, &a) - loss(&p, &b)) / (2.0 * h);
                assert!(
                    (fd - gx[i]).abs() < 1e-6,
                    "{act:?} input {i}: {fd} vs {}",
                    gx[i]
                );
            }
        }
    }
}
