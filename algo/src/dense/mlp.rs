//! The MLP on flat buffers: [`MlpShape`] (layer sizes and where each tensor sits in the flat
//! parameter vector) with its hand-written forward and backward passes, the [`Tape`] a
//! forward pass leaves for its backward pass, and [`DenseMlp`], shape plus f32 parameters.
//!
//! Separate from the product ([`super::matmul`]) it is built on: this is where the layer
//! arithmetic and the parameter layout live, the parts the value and model losses depend on.

use std::ops::Range;

use super::float::Real;
use super::matmul::{View, gemm};
use crate::nets::{Activation, MlpWeights};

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
