//! A fast `tanh` for f32 tensors.
//!
//! candle's CPU `tanh` calls libm per element (~8 ns each): on a 5000 x 64 batch that is most
//! of a policy forward pass. This rational approximation (the one Eigen uses for float) is
//! accurate to a few ulp and vectorizes. f64 tensors keep candle's exact `tanh`, so the
//! finite-difference tests run on exact arithmetic.

use candle_core::{CpuStorage, CustomOp1, DType, Layout, Shape, Tensor};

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
    q = q * x2 + 4.893_525_2e-3;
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
