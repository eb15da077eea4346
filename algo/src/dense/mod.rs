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

#[cfg(target_arch = "x86_64")]
mod avx512;
mod float;
mod matmul;
mod mlp;
mod row_norm;

pub use float::Real;
pub use matmul::{GemmCall, GemmReplay, View, gemm, record_gemms};
pub(crate) use mlp::ensure_len;
pub use mlp::{DenseMlp, MlpShape, Tape};
pub use row_norm::RowNorm;
