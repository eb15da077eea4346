//! A fast `tanh` for f32 tensors, the hidden layers' [`Activation`]s, and the fused kernels of
//! the hand-written passes.
//!
//! candle's CPU `tanh` calls libm per element (~8 ns each): on a 5000 x 64 batch that is most
//! of a policy forward pass. This rational approximation (the one Eigen uses for float) is
//! accurate to a few ulp and vectorizes. f64 tensors keep candle's exact `tanh`, so the
//! finite-difference tests run on exact arithmetic.

use candle_core::{CpuStorage, CustomOp1, DType, Layout, Shape, Tensor};
use serde::{Deserialize, Serialize};

/// tanh(x) for f32, max abs error ~2e-7 (Eigen's `generic_fast_tanh_float`).
#[inline]
pub fn tanh_f32(x: f32) -> f32 {
    // beyond +-7.9, tanh is 1 to within f32 rounding
    let x = x.clamp(-7.905_311, 7.905_311);
    let x2 = x * x;
    let mut p = x2 * -2.760_768_5e-16 + 2.000_188e-13;
    p = p * x2 + -8.604_672e-11;
    p = p * x2 + 5.122_297e-8;
    p = p * x2 + 1.485_722_4e-5;
    p = p * x2 + 6.372_619_3e-4;
    p = p * x2 + 4.893_524_6e-3;
    p *= x;
    let mut q = x2 * 1.198_258_4e-6 + 1.185_347_1e-4;
    q = q * x2 + 2.268_434_6e-3;
    q = q * x2 + 4.893_525e-3;
    p / q
}

struct FastTanh;

impl CustomOp1 for FastTanh {
    fn name(&self) -> &'static str {
        "fast-tanh"
    }

    fn cpu_fwd(
        &self,
        storage: &CpuStorage,
        layout: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (start, end) = layout
            .contiguous_offsets()
            .ok_or_else(|| candle_core::Error::Msg("fast-tanh needs a contiguous input".into()))?;
        match storage {
            CpuStorage::F32(v) => {
                let out: Vec<f32> = v[start..end].iter().map(|&x| tanh_f32(x)).collect();
                Ok((CpuStorage::F32(out), layout.shape().clone()))
            }
            _ => Err(candle_core::Error::Msg("fast-tanh is f32 only".into())),
        }
    }

    fn bwd(
        &self,
        _arg: &Tensor,
        res: &Tensor,
        grad_res: &Tensor,
    ) -> candle_core::Result<Option<Tensor>> {
        // d tanh(x) / dx = 1 - tanh(x)^2, from the saved output
        Ok(Some(grad_res.mul(&res.sqr()?.affine(-1.0, 1.0)?)?))
    }
}

/// tanh of a tensor: the fast kernel for f32, candle's exact one otherwise.
pub fn tanh(x: &Tensor) -> candle_core::Result<Tensor> {
    if x.dtype() == DType::F32 {
        x.contiguous()?.apply_op1(FastTanh)
    } else {
        x.tanh()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    #[test]
    fn fast_tanh_matches_libm_to_a_few_ulp() {
        let mut worst = 0f32;
        for i in -200_000..=200_000 {
            let x = i as f32 * 1e-4;
            worst = worst.max((tanh_f32(x) - x.tanh()).abs());
        }
        assert!(worst < 5e-7, "max error {worst}");
        assert_eq!(tanh_f32(100.0), tanh_f32(7.905_311));
    }

    #[test]
    fn fast_tanh_backward_is_one_minus_square() {
        let x = Var::new(&[-1.5f32, 0.0, 0.3, 4.0], &Device::Cpu).unwrap();
        let y = tanh(x.as_tensor()).unwrap();
        let g = y.sum_all().unwrap().backward().unwrap();
        let g: Vec<f32> = g.get(&x).unwrap().to_vec1().unwrap();
        for (gi, xi) in g.iter().zip([-1.5f32, 0.0, 0.3, 4.0]) {
            let want = 1.0 - xi.tanh().powi(2);
            assert!((gi - want).abs() < 1e-6, "{gi} vs {want}");
        }
    }
}

/// Hidden-layer nonlinearity. The output layer is always linear.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Activation {
    Tanh,
    Relu,
    /// x^2: with one hidden layer the network is a general quadratic form, which lets a reward
    /// head represent the linear-quadratic verification problem's reward exactly.
    Square,
}

impl Activation {
    pub fn name(self) -> &'static str {
        match self {
            Activation::Tanh => "tanh",
            Activation::Relu => "relu",
            Activation::Square => "square",
        }
    }

    pub fn from_name(s: &str) -> Option<Self> {
        match s {
            "tanh" => Some(Activation::Tanh),
            "relu" => Some(Activation::Relu),
            "square" => Some(Activation::Square),
            _ => None,
        }
    }

    pub fn apply(self, z: &Tensor) -> candle_core::Result<Tensor> {
        match self {
            Activation::Tanh => tanh(z),
            Activation::Relu => z.relu(),
            Activation::Square => z.sqr(),
        }
    }

    #[inline]
    pub fn apply_f32(self, z: f32) -> f32 {
        match self {
            Activation::Tanh => tanh_f32(z),
            // not f32::max, which would turn NaN into 0
            Activation::Relu => {
                if z < 0.0 {
                    0.0
                } else {
                    z
                }
            }
            Activation::Square => z * z,
        }
    }
}

/// Elementwise kernels of the hand-written forward and backward passes (no autograd):
/// `bias_act` fuses `act(z + b)` into one pass over `z`, `act_grad` fuses `g * act'(.)` with
/// the derivative taken from the saved output (tanh, relu) or pre-activation (square).
pub(crate) mod fused {
    use candle_core::{CpuStorage, CustomOp2, Layout, Shape, Tensor};

    use super::Activation;

    fn slices<'a, T>(v: &'a [T], l: &Layout) -> candle_core::Result<&'a [T]> {
        let (s, e) = l
            .contiguous_offsets()
            .ok_or_else(|| candle_core::Error::Msg("fused op needs contiguous inputs".into()))?;
        Ok(&v[s..e])
    }

    trait Float: Copy + Into<f64> {
        fn from_f64(x: f64) -> Self;
        fn tanh_fast(self) -> Self;
    }
    impl Float for f32 {
        fn from_f64(x: f64) -> Self {
            x as f32
        }
        fn tanh_fast(self) -> Self {
            super::tanh_f32(self)
        }
    }
    impl Float for f64 {
        fn from_f64(x: f64) -> Self {
            x
        }
        fn tanh_fast(self) -> Self {
            self.tanh()
        }
    }

    /// Fills a new vector of `len` values by `f(offset, chunk)` over row-aligned chunks, in
    /// parallel on candle's thread pool when it is large enough to be worth it.
    fn par_fill<T: Copy + Send + Sync>(
        len: usize,
        row: usize,
        f: impl Fn(usize, &mut [std::mem::MaybeUninit<T>]) + Send + Sync,
    ) -> Vec<T> {
        use rayon::prelude::*;
        const PARALLEL_FROM: usize = 1 << 16;
        let mut out: Vec<T> = Vec::with_capacity(len);
        let spare = &mut out.spare_capacity_mut()[..len];
        let threads = candle_core::utils::get_num_threads().max(1);
        if threads == 1 || len < PARALLEL_FROM {
            f(0, spare);
        } else {
            let per = (len / row).div_ceil(threads).max(1) * row;
            spare
                .par_chunks_mut(per)
                .enumerate()
                .for_each(|(i, chunk)| f(i * per, chunk));
        }
        // SAFETY: `f` wrote every element of `spare` (each call fills its whole chunk)
        unsafe { out.set_len(len) };
        out
    }

    fn bias_act_kernel<T>(z: &[T], b: &[T], act: Activation) -> Vec<T>
    where
        T: Float + std::ops::Add<Output = T> + PartialOrd + Send + Sync,
    {
        let o = b.len();
        let zero = T::from_f64(0.0);
        par_fill(z.len(), o, |off, out| {
            for (r, row) in out.chunks_mut(o).enumerate() {
                let zr = &z[off + r * o..off + (r + 1) * o];
                for ((y, &z), &b) in row.iter_mut().zip(zr).zip(b) {
                    let v = z + b;
                    y.write(match act {
                        Activation::Tanh => v.tanh_fast(),
                        // written so that NaN propagates (f32::max would turn it into 0)
                        Activation::Relu => {
                            if v < zero {
                                zero
                            } else {
                                v
                            }
                        }
                        // square keeps the pre-activation: the caller squares it
                        Activation::Square => v,
                    });
                }
            }
        })
    }

    fn act_grad_kernel<T>(g: &[T], saved: &[T], act: Activation) -> Vec<T>
    where
        T: Float + std::ops::Mul<Output = T> + std::ops::Sub<Output = T> + PartialOrd + Send + Sync,
    {
        let (zero, one, two) = (T::from_f64(0.0), T::from_f64(1.0), T::from_f64(2.0));
        par_fill(g.len(), 1, |off, out| {
            let (gs, hs) = (&g[off..off + out.len()], &saved[off..off + out.len()]);
            for ((y, &g), &h) in out.iter_mut().zip(gs).zip(hs) {
                y.write(match act {
                    Activation::Tanh => g * (one - h * h),
                    Activation::Relu => {
                        if h <= zero {
                            zero
                        } else {
                            g
                        }
                    }
                    Activation::Square => g * two * h,
                });
            }
        })
    }

    /// The forward pass of an op of two inputs of one float dtype, by its kernel for that dtype;
    /// the output has the first input's shape.
    fn pair_fwd(
        name: &str,
        (s1, l1): (&CpuStorage, &Layout),
        (s2, l2): (&CpuStorage, &Layout),
        act: Activation,
        f32_kernel: fn(&[f32], &[f32], Activation) -> Vec<f32>,
        f64_kernel: fn(&[f64], &[f64], Activation) -> Vec<f64>,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let out = match (s1, s2) {
            (CpuStorage::F32(x), CpuStorage::F32(y)) => {
                CpuStorage::F32(f32_kernel(slices(x, l1)?, slices(y, l2)?, act))
            }
            (CpuStorage::F64(x), CpuStorage::F64(y)) => {
                CpuStorage::F64(f64_kernel(slices(x, l1)?, slices(y, l2)?, act))
            }
            _ => {
                return Err(candle_core::Error::Msg(format!(
                    "{name}: f32 or f64, same dtype"
                )));
            }
        };
        Ok((out, l1.shape().clone()))
    }

    /// A fused op: `$kernel` over two inputs of one float dtype, with the activation it holds.
    macro_rules! pair_op {
        ($op:ident, $name:literal, $kernel:ident) => {
            struct $op(Activation);

            impl CustomOp2 for $op {
                fn name(&self) -> &'static str {
                    $name
                }
                fn cpu_fwd(
                    &self,
                    s1: &CpuStorage,
                    l1: &Layout,
                    s2: &CpuStorage,
                    l2: &Layout,
                ) -> candle_core::Result<(CpuStorage, Shape)> {
                    pair_fwd($name, (s1, l1), (s2, l2), self.0, $kernel, $kernel)
                }
            }
        };
    }

    pair_op!(BiasAct, "bias-act", bias_act_kernel);
    pair_op!(ActGrad, "act-grad", act_grad_kernel);

    /// `act(z + b)` for `z` `[N, out]` and `b` `[out]`; for square, returns `z + b` (the value
    /// the backward pass needs; square it for the output).
    pub fn bias_act(z: &Tensor, b: &Tensor, act: Activation) -> candle_core::Result<Tensor> {
        z.contiguous()?
            .apply_op2_no_bwd(&b.contiguous()?, &BiasAct(act))
    }

    /// `g * act'`, with `saved` what [`bias_act`] returned.
    pub fn act_grad(g: &Tensor, saved: &Tensor, act: Activation) -> candle_core::Result<Tensor> {
        g.contiguous()?
            .apply_op2_no_bwd(&saved.contiguous()?, &ActGrad(act))
    }
}
