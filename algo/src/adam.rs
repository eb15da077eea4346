//! Adam (Kingma & Ba) over a list of `Var`s, with its state on the host so that it can be
//! checkpointed exactly and a non-finite gradient can be refused before anything is written.

use candle_core::backprop::GradStore;
use candle_core::{DType, Tensor, Var};

use crate::config::AdamConfig;
use crate::error::{AlgoError, Result};
use crate::nets::DEVICE;

#[derive(Debug, Clone, PartialEq)]
pub struct Adam {
    pub cfg: AdamConfig,
    /// Steps taken so far (for the bias correction).
    pub step: u64,
    /// First and second moment estimates, one vector per variable.
    pub m: Vec<Vec<f64>>,
    pub v: Vec<Vec<f64>>,
}

/// Gradients of `vars` as host vectors (zero for a variable the loss does not touch).
pub(crate) fn host_grads(vars: &[Var], grads: &GradStore) -> Result<Vec<Vec<f64>>> {
    vars.iter()
        .map(|v| match grads.get(v.as_tensor()) {
            Some(g) => Ok(g.to_dtype(DType::F64)?.flatten_all()?.to_vec1::<f64>()?),
            None => Ok(vec![0.0; v.elem_count()]),
        })
        .collect()
}

impl Adam {
    pub fn new(cfg: &AdamConfig, vars: &[Var]) -> Self {
        Adam {
            cfg: cfg.clone(),
            step: 0,
            m: vars.iter().map(|v| vec![0.0; v.elem_count()]).collect(),
            v: vars.iter().map(|v| vec![0.0; v.elem_count()]).collect(),
        }
    }

    /// One step on the gradients in `grads`. Returns the gradient's global norm (before
    /// clipping). A non-finite gradient is refused and nothing changes.
    pub fn step(&mut self, vars: &[Var], grads: &GradStore) -> Result<f64> {
        let g = host_grads(vars, grads)?;
        self.step_host(vars, g)
    }

    pub(crate) fn step_host(&mut self, vars: &[Var], mut g: Vec<Vec<f64>>) -> Result<f64> {
        if vars.len() != self.m.len()
            || vars
                .iter()
                .zip(&self.m)
                .any(|(v, m)| v.elem_count() != m.len())
        {
            return Err(AlgoError::BadShape {
                what: "adam variables",
                got: vars.len(),
                expected: self.m.len(),
            });
        }
        let norm = g.iter().flatten().map(|x| x * x).sum::<f64>().sqrt();
        if !norm.is_finite() {
            return Err(AlgoError::NonFinite { what: "gradient" });
        }
        if let Some(max) = self.cfg.max_grad_norm
            && norm > max
        {
            let s = max / norm;
            g.iter_mut().flatten().for_each(|x| *x *= s);
        }
        let (b1, b2) = (self.cfg.beta1, self.cfg.beta2);
        let t = (self.step + 1) as i32;
        let lr_t = self.cfg.lr * (1.0 - b2.powi(t)).sqrt() / (1.0 - b1.powi(t));
        let mut new_values = Vec::with_capacity(vars.len());
        for (i, var) in vars.iter().enumerate() {
            let mut p: Vec<f64> = var
                .as_tensor()
                .to_dtype(DType::F64)?
                .flatten_all()?
                .to_vec1()?;
            let (m, v) = (&mut self.m[i], &mut self.v[i]);
            for j in 0..p.len() {
                m[j] = b1 * m[j] + (1.0 - b1) * g[i][j];
                v[j] = b2 * v[j] + (1.0 - b2) * g[i][j] * g[i][j];
                p[j] -= lr_t * m[j] / (v[j].sqrt() + self.cfg.eps);
            }
            new_values.push(Tensor::from_vec(p, var.shape(), &DEVICE)?.to_dtype(var.dtype())?);
        }
        for (var, t) in vars.iter().zip(new_values) {
            var.set(&t)?;
        }
        self.step += 1;
        Ok(norm)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn adam_minimizes_a_quadratic_and_refuses_nan() {
        let x = Var::new(&[3.0f32, -2.0], &DEVICE).unwrap();
        let cfg = AdamConfig {
            lr: 0.1,
            ..AdamConfig::default()
        };
        let mut opt = Adam::new(&cfg, std::slice::from_ref(&x));
        for _ in 0..300 {
            let loss = x.as_tensor().sqr().unwrap().sum_all().unwrap();
            opt.step(std::slice::from_ref(&x), &loss.backward().unwrap())
                .unwrap();
        }
        let v: Vec<f32> = x.as_tensor().to_vec1().unwrap();
        assert!(v.iter().all(|a| a.abs() < 1e-2), "{v:?}");
        let before = opt.clone();
        let loss = x
            .as_tensor()
            .affine(f64::NAN, 0.0)
            .unwrap()
            .sum_all()
            .unwrap();
        let err = opt.step(std::slice::from_ref(&x), &loss.backward().unwrap());
        assert!(matches!(err, Err(AlgoError::NonFinite { .. })));
        assert_eq!(opt, before);
        assert_eq!(x.as_tensor().to_vec1::<f32>().unwrap(), v);
    }
}
