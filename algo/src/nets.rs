//! Multi-layer perceptrons, two ways: [`Mlp`] holds candle `Var`s for training and
//! differentiation; [`MlpWeights`] is the same network as plain `Vec<f32>`s, for snapshots
//! and for the allocation-free forward pass actors run per step.
//!
//! Weights are stored `[in, out]` row-major, so a layer is `y = x W + b` on a batch of rows.

use candle_core::{DType, Device, Tensor, Var};
use rand::Rng;
use rand_distr::StandardNormal;

use crate::error::{AlgoError, Result};
pub use crate::ops::Activation;
use crate::ops::fused;

/// Every tensor of this crate lives on the CPU: the learner is small enough that candle's CPU
/// backend (gemm with its own threads) beats moving data to an accelerator.
pub const DEVICE: Device = Device::Cpu;

/// An MLP's parameters as tensors: either the live `Var`s (gradients flow into them) or
/// frozen copies (constants to autodiff, still differentiable in the input).
#[derive(Clone, Debug)]
pub struct MlpParams {
    pub activation: Activation,
    /// `(W [in, out], b [out])` per layer.
    pub layers: Vec<(Tensor, Tensor)>,
}

/// What a forward pass leaves behind for the hand-written tangent and adjoint passes.
#[derive(Debug, Clone)]
pub(crate) struct Cache {
    /// The input of each layer: x, h_1, ..., h_{L-1}.
    pub inputs: Vec<Tensor>,
    /// What `act_grad` needs per hidden layer: the output h (tanh, relu) or the
    /// pre-activation z (square).
    pub saved: Vec<Tensor>,
}

impl MlpParams {
    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let last = self.layers.len() - 1;
        let mut h = x.clone();
        for (l, (w, b)) in self.layers.iter().enumerate() {
            let z = h.matmul(w)?.broadcast_add(b)?;
            h = if l < last {
                self.activation.apply(&z)?
            } else {
                z
            };
        }
        Ok(h)
    }

    /// The forward pass of frozen parameters with fused bias + activation kernels, keeping
    /// what the hand-written adjoint and tangent passes need. No autodiff graph is built.
    pub(crate) fn forward_cached(&self, x: &Tensor) -> candle_core::Result<(Tensor, Cache)> {
        let last = self.layers.len() - 1;
        let mut inputs = Vec::with_capacity(self.layers.len());
        let mut saved = Vec::with_capacity(last);
        let mut h = x.clone();
        for (l, (w, b)) in self.layers.iter().enumerate() {
            inputs.push(h.clone());
            let z = h.matmul(w)?;
            h = if l < last {
                let s = fused::bias_act(&z, b, self.activation)?;
                let out = if self.activation == Activation::Square {
                    s.sqr()?
                } else {
                    s.clone()
                };
                saved.push(s);
                out
            } else {
                z.broadcast_add(b)?
            };
        }
        Ok((h, Cache { inputs, saved }))
    }

    /// The forward pass of frozen parameters, nothing kept.
    pub(crate) fn forward_frozen(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let last = self.layers.len() - 1;
        let mut h = x.clone();
        for (l, (w, b)) in self.layers.iter().enumerate() {
            let z = h.matmul(w)?;
            h = if l < last {
                let s = fused::bias_act(&z, b, self.activation)?;
                if self.activation == Activation::Square {
                    s.sqr()?
                } else {
                    s
                }
            } else {
                z.broadcast_add(b)?
            };
        }
        Ok(h)
    }

    /// Adjoint pass for the input: `g_out` (`[N, out]`) to `g_x` (`[N, in]`); no parameter
    /// gradients are computed.
    pub(crate) fn backward_input(&self, c: &Cache, g_out: &Tensor) -> candle_core::Result<Tensor> {
        let mut g = g_out.clone();
        for l in (0..self.layers.len()).rev() {
            g = g.matmul(&self.layers[l].0.t()?)?;
            if l > 0 {
                g = fused::act_grad(&g, &c.saved[l - 1], self.activation)?;
            }
        }
        Ok(g)
    }

    /// Adjoint pass for the parameters: the gradient of `sum(g_out * out)` with respect to
    /// W_0, b_0, W_1, b_1, ..., flat in f64.
    pub(crate) fn backward_params(
        &self,
        c: &Cache,
        g_out: &Tensor,
    ) -> candle_core::Result<Vec<f64>> {
        let layers = self.layers.len();
        let mut parts: Vec<Vec<f64>> = vec![Vec::new(); 2 * layers];
        let mut g = g_out.clone();
        for l in (0..layers).rev() {
            parts[2 * l] = c.inputs[l]
                .t()?
                .matmul(&g)?
                .to_dtype(DType::F64)?
                .flatten_all()?
                .to_vec1()?;
            parts[2 * l + 1] = g.sum(0)?.to_dtype(DType::F64)?.to_vec1()?;
            if l > 0 {
                let gh = g.matmul(&self.layers[l].0.t()?)?;
                g = fused::act_grad(&gh, &c.saved[l - 1], self.activation)?;
            }
        }
        Ok(parts.concat())
    }

    /// Forward-mode pass: the output's tangent for a parameter tangent `d` (`(dW, db)` per
    /// layer) at a fixed input: dz_l = h_{l-1} dW_l + db_l + (act'(z_{l-1}) dz_{l-1}) W_l.
    pub(crate) fn tangent(&self, c: &Cache, d: &[(Tensor, Tensor)]) -> candle_core::Result<Tensor> {
        let mut dz: Option<Tensor> = None;
        for (l, (dw, db)) in d.iter().enumerate() {
            let mut z = c.inputs[l].matmul(dw)?.broadcast_add(db)?;
            if let Some(prev) = &dz {
                let dh = fused::act_grad(prev, &c.saved[l - 1], self.activation)?;
                z = z.add(&dh.matmul(&self.layers[l].0)?)?;
            }
            dz = Some(z);
        }
        Ok(dz.expect("at least one layer"))
    }
}

/// A trainable MLP `sizes[0] -> ... -> sizes[L]`, hidden activation, linear output.
#[derive(Debug)]
pub struct Mlp {
    sizes: Vec<usize>,
    activation: Activation,
    weights: Vec<Var>,
    biases: Vec<Var>,
}

/// A `rows x cols` matrix with orthonormal rows or columns (whichever are fewer), times `gain`:
/// the orthogonal initialisation of Saxe et al. that OpenAI baselines and sb3 use.
fn orthogonal(rows: usize, cols: usize, gain: f64, rng: &mut impl Rng) -> Vec<f64> {
    let (big, small) = (rows.max(cols), rows.min(cols));
    let mut q: Vec<Vec<f64>> = Vec::with_capacity(small);
    while q.len() < small {
        let mut v: Vec<f64> = (0..big).map(|_| rng.sample(StandardNormal)).collect();
        for u in &q {
            let d: f64 = v.iter().zip(u).map(|(a, b)| a * b).sum();
            v.iter_mut().zip(u).for_each(|(a, b)| *a -= d * b);
        }
        let n = v.iter().map(|a| a * a).sum::<f64>().sqrt();
        if n > 1e-6 {
            v.iter_mut().for_each(|a| *a /= n);
            q.push(v);
        }
    }
    let mut w = vec![0.0; rows * cols];
    for i in 0..rows {
        for j in 0..cols {
            w[i * cols + j] = gain * if rows >= cols { q[j][i] } else { q[i][j] };
        }
    }
    w
}

impl Mlp {
    /// Orthogonal init with gain sqrt(2) on hidden layers and `output_gain` on the last, zero
    /// biases.
    pub fn new(
        sizes: &[usize],
        activation: Activation,
        output_gain: f64,
        dtype: DType,
        rng: &mut impl Rng,
    ) -> Result<Self> {
        let layers = Self::init_layers(sizes, output_gain, rng)?;
        let mut weights = Vec::new();
        let mut biases = Vec::new();
        for (l, w) in layers.into_iter().enumerate() {
            let (i, o) = (sizes[l], sizes[l + 1]);
            let w = Tensor::from_vec(w, (i, o), &DEVICE)?.to_dtype(dtype)?;
            weights.push(Var::from_tensor(&w)?);
            biases.push(Var::zeros(o, dtype, &DEVICE)?);
        }
        Ok(Mlp {
            sizes: sizes.to_vec(),
            activation,
            weights,
            biases,
        })
    }

    /// The weights [`Mlp::new`] starts from (f64, one `[in, out]` matrix per layer).
    fn init_layers(sizes: &[usize], output_gain: f64, rng: &mut impl Rng) -> Result<Vec<Vec<f64>>> {
        if sizes.len() < 2 || sizes.contains(&0) {
            return Err(AlgoError::InvalidConfig {
                field: "hidden",
                reason: format!("bad layer sizes {sizes:?}"),
            });
        }
        let layers = sizes.len() - 1;
        Ok((0..layers)
            .map(|l| {
                let gain = if l + 1 == layers {
                    output_gain
                } else {
                    std::f64::consts::SQRT_2
                };
                orthogonal(sizes[l], sizes[l + 1], gain, rng)
            })
            .collect())
    }

    /// [`Mlp::new`]'s initial values as plain f32 weights, from the same random stream.
    pub fn init_weights(
        sizes: &[usize],
        activation: Activation,
        output_gain: f64,
        rng: &mut impl Rng,
    ) -> Result<MlpWeights> {
        let layers = Self::init_layers(sizes, output_gain, rng)?;
        Ok(MlpWeights {
            sizes: sizes.to_vec(),
            activation,
            biases: sizes[1..].iter().map(|&o| vec![0.0; o]).collect(),
            weights: layers
                .into_iter()
                .map(|w| w.into_iter().map(|x| x as f32).collect())
                .collect(),
        })
    }

    pub fn sizes(&self) -> &[usize] {
        &self.sizes
    }

    pub fn activation(&self) -> Activation {
        self.activation
    }

    pub fn input_dim(&self) -> usize {
        self.sizes[0]
    }

    pub fn output_dim(&self) -> usize {
        self.sizes[self.sizes.len() - 1]
    }

    pub fn dtype(&self) -> DType {
        self.weights[0].dtype()
    }

    /// The trainable variables in a fixed order: W_0, b_0, W_1, b_1, ...
    pub fn vars(&self) -> Vec<Var> {
        self.weights
            .iter()
            .zip(&self.biases)
            .flat_map(|(w, b)| [w.clone(), b.clone()])
            .collect()
    }

    pub fn num_params(&self) -> usize {
        self.sizes.windows(2).map(|w| w[0] * w[1] + w[1]).sum()
    }

    /// Live parameters: gradients flow into the `Var`s.
    pub fn params(&self) -> MlpParams {
        MlpParams {
            activation: self.activation,
            layers: self
                .weights
                .iter()
                .zip(&self.biases)
                .map(|(w, b)| (w.as_tensor().clone(), b.as_tensor().clone()))
                .collect(),
        }
    }

    /// Frozen parameters: copies of the current values, constants to autodiff. A copy, not
    /// `Tensor::detach`: a detached tensor shares the `Var`'s storage and would follow later
    /// `Var::set` calls (the line search moves theta while theta_old must stay put).
    pub fn detached(&self) -> Result<MlpParams> {
        let frozen = |v: &Var| -> Result<Tensor> { Ok(v.as_tensor().copy()?.detach()) };
        Ok(MlpParams {
            activation: self.activation,
            layers: self
                .weights
                .iter()
                .zip(&self.biases)
                .map(|(w, b)| Ok((frozen(w)?, frozen(b)?)))
                .collect::<Result<_>>()?,
        })
    }

    /// Forward pass with live parameters.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        Ok(self.params().forward(x)?)
    }

    /// Copies the values of `other` (same sizes) into this net's variables.
    pub fn assign(&self, other: &Mlp) -> Result<()> {
        for (a, b) in self.vars().iter().zip(other.vars()) {
            a.set(b.as_tensor())?;
        }
        Ok(())
    }

    /// The plain-Rust copy of this net, in f32.
    pub fn to_weights(&self) -> Result<MlpWeights> {
        let flat = |v: &Var| -> Result<Vec<f32>> {
            Ok(v.as_tensor()
                .to_dtype(DType::F32)?
                .flatten_all()?
                .to_vec1()?)
        };
        Ok(MlpWeights {
            sizes: self.sizes.clone(),
            activation: self.activation,
            weights: self.weights.iter().map(flat).collect::<Result<_>>()?,
            biases: self.biases.iter().map(flat).collect::<Result<_>>()?,
        })
    }

    /// A trainable net holding `w`'s values.
    pub fn from_weights(w: &MlpWeights, dtype: DType) -> Result<Self> {
        w.check()?;
        let mut weights = Vec::new();
        let mut biases = Vec::new();
        for l in 0..w.sizes.len() - 1 {
            let (i, o) = (w.sizes[l], w.sizes[l + 1]);
            let t = Tensor::from_slice(&w.weights[l], (i, o), &DEVICE)?.to_dtype(dtype)?;
            weights.push(Var::from_tensor(&t)?);
            let t = Tensor::from_slice(&w.biases[l], o, &DEVICE)?.to_dtype(dtype)?;
            biases.push(Var::from_tensor(&t)?);
        }
        Ok(Mlp {
            sizes: w.sizes.clone(),
            activation: w.activation,
            weights,
            biases,
        })
    }

    /// An independent copy (new `Var`s with the same values).
    pub fn deep_clone(&self) -> Result<Self> {
        let copy = |v: &Var| -> Result<Var> { Ok(Var::from_tensor(&v.as_tensor().copy()?)?) };
        Ok(Mlp {
            sizes: self.sizes.clone(),
            activation: self.activation,
            weights: self.weights.iter().map(copy).collect::<Result<_>>()?,
            biases: self.biases.iter().map(copy).collect::<Result<_>>()?,
        })
    }
}

/// An MLP as plain `f32` vectors: the snapshot format and the actors' inference path.
#[derive(Debug, Clone, PartialEq)]
pub struct MlpWeights {
    pub sizes: Vec<usize>,
    pub activation: Activation,
    /// `[in, out]` row-major per layer.
    pub weights: Vec<Vec<f32>>,
    pub biases: Vec<Vec<f32>>,
}

impl MlpWeights {
    /// Checks that every array has the size `sizes` implies.
    pub fn check(&self) -> Result<()> {
        let layers = self.sizes.len().saturating_sub(1);
        if layers == 0 || self.weights.len() != layers || self.biases.len() != layers {
            return Err(AlgoError::SnapshotMismatch(format!(
                "mlp with sizes {:?} has {} weight and {} bias arrays",
                self.sizes,
                self.weights.len(),
                self.biases.len()
            )));
        }
        for l in 0..layers {
            let (i, o) = (self.sizes[l], self.sizes[l + 1]);
            // sizes come from a snapshot's metadata: a product that overflows is a mismatch
            if i.checked_mul(o) != Some(self.weights[l].len()) || self.biases[l].len() != o {
                return Err(AlgoError::SnapshotMismatch(format!(
                    "mlp layer {l} should be {i}x{o}"
                )));
            }
        }
        Ok(())
    }

    pub fn input_dim(&self) -> usize {
        self.sizes[0]
    }

    pub fn output_dim(&self) -> usize {
        self.sizes[self.sizes.len() - 1]
    }

    /// The widest layer: the scratch size [`MlpWeights::forward`] needs.
    pub fn max_width(&self) -> usize {
        self.sizes.iter().copied().max().unwrap_or(0)
    }

    /// One row through the net with no allocation: `a` and `b` are scratch of at least
    /// [`MlpWeights::max_width`] each; the output is written to `out`.
    pub fn forward(&self, x: &[f32], a: &mut [f32], b: &mut [f32], out: &mut [f32]) {
        let layers = self.sizes.len() - 1;
        let (mut a, mut b) = (a, b);
        a[..x.len()].copy_from_slice(x);
        for l in 0..layers {
            let (i, o) = (self.sizes[l], self.sizes[l + 1]);
            let y = &mut b[..o];
            y.copy_from_slice(&self.biases[l]);
            for (k, &xk) in a[..i].iter().enumerate() {
                let row = &self.weights[l][k * o..(k + 1) * o];
                for (yj, wj) in y.iter_mut().zip(row) {
                    *yj += xk * wj;
                }
            }
            if l + 1 < layers {
                y.iter_mut()
                    .for_each(|v| *v = self.activation.apply_f32(*v));
            }
            std::mem::swap(&mut a, &mut b);
        }
        out.copy_from_slice(&a[..self.output_dim()]);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn orthogonal_init_has_orthonormal_columns() {
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let (r, c) = (7, 3);
        let w = orthogonal(r, c, 1.0, &mut rng);
        for a in 0..c {
            for b in 0..c {
                let d: f64 = (0..r).map(|i| w[i * c + a] * w[i * c + b]).sum();
                assert!((d - if a == b { 1.0 } else { 0.0 }).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn plain_forward_matches_candle_forward() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        for act in [Activation::Tanh, Activation::Relu, Activation::Square] {
            let net = Mlp::new(&[5, 16, 8, 3], act, 1.0, DType::F32, &mut rng).unwrap();
            let x: Vec<f32> = (0..5 * 4).map(|i| (i as f32 * 0.37).sin()).collect();
            let xt = Tensor::from_slice(&x, (4, 5), &DEVICE).unwrap();
            let want: Vec<Vec<f32>> = net.forward(&xt).unwrap().to_vec2().unwrap();
            let plain = net.to_weights().unwrap();
            let (mut a, mut b) = (vec![0.0; 16], vec![0.0; 16]);
            let mut out = [0f32; 3];
            for (row, want_row) in want.iter().enumerate() {
                plain.forward(&x[row * 5..row * 5 + 5], &mut a, &mut b, &mut out);
                for (o, w) in out.iter().zip(want_row) {
                    assert!((o - w).abs() < 1e-5, "{act:?}: {o} vs {w}");
                }
            }
            let back = Mlp::from_weights(&plain, DType::F32).unwrap();
            let again: Vec<Vec<f32>> = back.forward(&xt).unwrap().to_vec2().unwrap();
            assert_eq!(again, want);
        }
    }
}
