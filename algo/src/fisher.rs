//! The analytic Fisher-vector product of the Gaussian policy (ALGORITHM.md step 6).
//!
//! At theta_old the Hessian of the mean KL(pi_old || pi_theta) is block diagonal:
//! `F v = (1/S) J^T diag(1/sigma^2) J v_mu` on the mean network's parameters and `2 v_ls` on
//! the log_std block, J the Jacobian of mu over the S rows. `J v` is computed by exact
//! forward-mode (tangent) propagation through the MLP and `J^T u` by one hand-written adjoint
//! pass, both reusing the activations of a single forward pass cached at construction: no
//! autodiff graph, no second-order differentiation.

use candle_core::{DType, Tensor};

use crate::error::{AlgoError, Result};
use crate::nets::{Cache, DEVICE, MlpParams};
use crate::policy::GaussianPolicy;

pub struct Fisher {
    params: MlpParams,
    cache: Cache,
    /// 1 / (S sigma^2) per action dimension, `[1, m]`.
    scale: Tensor,
    /// `(in, out)` of every layer.
    shapes: Vec<(usize, usize)>,
    act_dim: usize,
    dtype: DType,
}

impl Fisher {
    /// The Fisher at the policy's current theta on the normalized observations `obs_n`
    /// (`[S, n]`, the subsample it is evaluated on).
    pub fn new(policy: &GaussianPolicy, obs_n: &Tensor) -> Result<Self> {
        let params = policy.mu().detached()?;
        let (_, cache) = params.forward_cached(obs_n)?;
        let rows = obs_n.dim(0)? as f64;
        let scale = policy
            .log_std()
            .as_tensor()
            .detach()
            .affine(-2.0, 0.0)?
            .exp()?
            .affine(1.0 / rows, 0.0)?
            .unsqueeze(0)?;
        let shapes = policy
            .mu()
            .sizes()
            .windows(2)
            .map(|w| (w[0], w[1]))
            .collect();
        Ok(Fisher {
            params,
            cache,
            scale,
            shapes,
            act_dim: policy.act_dim(),
            dtype: policy.dtype(),
        })
    }

    pub fn dim(&self) -> usize {
        self.shapes.iter().map(|(i, o)| i * o + o).sum::<usize>() + self.act_dim
    }

    /// F v, undamped.
    pub fn product(&self, v: &[f64]) -> Result<Vec<f64>> {
        if v.len() != self.dim() {
            return Err(AlgoError::BadShape {
                what: "fisher vector",
                got: v.len(),
                expected: self.dim(),
            });
        }
        let t = |s: &[f64], shape: &[usize]| -> Result<Tensor> {
            Ok(Tensor::from_slice(s, shape, &DEVICE)?.to_dtype(self.dtype)?)
        };
        let mut off = 0;
        let mut d = Vec::with_capacity(self.shapes.len());
        for &(i, o) in &self.shapes {
            d.push((
                t(&v[off..off + i * o], &[i, o])?,
                t(&v[off + i * o..off + i * o + o], &[o])?,
            ));
            off += i * o + o;
        }
        // J v by forward mode, u = diag(1/sigma^2) J v / S, then J^T u by the adjoint pass
        let u = self
            .params
            .tangent(&self.cache, &d)?
            .broadcast_mul(&self.scale)?;
        let mut flat = self.params.backward_params(&self.cache, &u)?;
        // log_std block: d^2 KL / d log_std^2 = 2 at theta_old
        flat.extend(v[off..].iter().map(|x| 2.0 * x));
        Ok(flat)
    }
}
