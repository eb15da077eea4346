//! Host-side plumbing every part of the estimator shares: tensors to and from `Vec<f64>`, and
//! the elementwise difference and mean of advantage vectors.
//!
//! Apart so that each phase's module holds its own arithmetic and imports these few
//! conversions instead of redefining them.

use candle_core::{DType, Tensor};

use crate::error::Result;
use crate::nets::DEVICE;

pub(super) fn tensor(v: Vec<f64>, dtype: DType) -> Result<Tensor> {
    let n = v.len();
    Ok(Tensor::from_vec(v, n, &DEVICE)?.to_dtype(dtype)?)
}

pub(super) fn to_host(t: &Tensor) -> Result<Vec<f64>> {
    Ok(t.to_dtype(DType::F64)?.to_vec1()?)
}

pub(super) fn sub(a: &[f64], b: &[f64]) -> Vec<f64> {
    a.iter().zip(b).map(|(x, y)| x - y).collect()
}

pub(super) fn mean(x: &[f64]) -> f64 {
    x.iter().sum::<f64>() / x.len().max(1) as f64
}
