//! The multi-step loss and its backpropagation through the K-step unroll ([`Unroll`]), on
//! borrowed views of the parameters ([`ModelView`]) and the windows ([`WindowView`]).
//!
//! Generic over the float and free of any optimizer state, so that the kernels can be tested
//! in f64 against finite differences and timed by the benchmarks without a trainer around
//! them.

use mscv_types::WindowBatch;

use crate::dense::{MlpShape, Real, RowNorm, Tape, ensure_len};

/// The model's parameters and statistics as the kernels read them.
#[derive(Debug, Clone, Copy)]
pub struct ModelView<'a, T> {
    pub d_shape: &'a MlpShape,
    pub d: &'a [T],
    pub r_shape: &'a MlpShape,
    pub r: &'a [T],
    pub obs: &'a RowNorm<T>,
    pub delta: &'a RowNorm<T>,
}

/// `count` windows of `k` steps: states `[count, k + 1, n]`, actions `[count, k, m]`,
/// rewards `[count, k]`, as in [`WindowBatch`].
#[derive(Debug, Clone, Copy)]
pub struct WindowView<'a, T> {
    pub obs: &'a [T],
    pub actions: &'a [T],
    pub rewards: &'a [T],
    pub count: usize,
    pub k: usize,
    pub n: usize,
    pub m: usize,
}

impl<'a, T> WindowView<'a, T> {
    /// Windows `r` of these.
    pub fn windows(&self, r: std::ops::Range<usize>) -> Self {
        let (k, n, m) = (self.k, self.n, self.m);
        WindowView {
            obs: &self.obs[r.start * (k + 1) * n..r.end * (k + 1) * n],
            actions: &self.actions[r.start * k * m..r.end * k * m],
            rewards: &self.rewards[r.start * k..r.end * k],
            count: r.len(),
            k,
            n,
            m,
        }
    }
}

impl<'a> WindowView<'a, f32> {
    pub fn of(w: &'a WindowBatch) -> Self {
        WindowView {
            obs: &w.obs,
            actions: &w.actions,
            rewards: &w.rewards,
            count: w.count(),
            k: w.k,
            n: w.obs_dim,
            m: w.act_dim,
        }
    }
}

/// What the forward pass of imagined step j keeps (rows are windows).
#[derive(Debug, Clone, Default)]
struct StepTape<T> {
    /// norm(s^_j), `[c, n]`.
    sn: Vec<T>,
    /// D's input `[norm(s^_j), a_j]`.
    d_in: Vec<T>,
    d_tape: Tape<T>,
    /// s^_{j+1}.
    s_next: Vec<T>,
    /// norm(s^_{j+1}).
    sn_next: Vec<T>,
    /// R's input `[norm(s^_j), a_j, norm(s^_{j+1})]`.
    r_in: Vec<T>,
    r_tape: Tape<T>,
    /// (s^_{j+1} - s_{j+1}) / std.
    err_s: Vec<T>,
    /// r^_j - r_j.
    err_r: Vec<T>,
}

/// The multi-step loss of ALGORITHM.md "Model training" and its gradient by backpropagation
/// through the K-step unroll, by hand: forward with [`Unroll::loss`], then
/// [`Unroll::backward`]. Generic so the tests can check the f32 kernels against the same
/// code in f64 and against finite differences.
#[derive(Debug, Clone, Default)]
pub struct Unroll<T> {
    steps: Vec<StepTape<T>>,
    rows: usize,
    s_hat0: Vec<T>,
    g_snext: Vec<T>,
    g_dout: Vec<T>,
    g_din: Vec<T>,
    g_rin: Vec<T>,
    g_r: Vec<T>,
    carry: Vec<T>,
    /// D's and R's weights transposed, once per backward pass through the K steps.
    d_t: Vec<T>,
    r_t: Vec<T>,
}

// index loops over the state's coordinates read like the equations they implement
#[allow(clippy::needless_range_loop)]
impl<T: Real> Unroll<T> {
    pub fn new() -> Self {
        Unroll {
            steps: Vec::new(),
            rows: 0,
            s_hat0: Vec::new(),
            g_snext: Vec::new(),
            g_dout: Vec::new(),
            g_din: Vec::new(),
            g_rin: Vec::new(),
            g_r: Vec::new(),
            carry: Vec::new(),
            d_t: Vec::new(),
            r_t: Vec::new(),
        }
    }

    /// The loss of the model on `w`: `(loss, state part, reward part before alpha)`. Keeps
    /// the unroll for [`Unroll::backward`].
    pub fn loss(
        &mut self,
        p: &ModelView<'_, T>,
        w: &WindowView<'_, T>,
        alpha: f64,
    ) -> (f64, f64, f64) {
        let (c, k, n, m) = (w.count, w.k, w.n, w.m);
        self.rows = c;
        if self.steps.len() < k {
            self.steps.resize_with(k, StepTape::default);
        }
        ensure_len(&mut self.s_hat0, c * n);
        for r in 0..c {
            self.s_hat0[r * n..(r + 1) * n]
                .copy_from_slice(&w.obs[r * (k + 1) * n..r * (k + 1) * n + n]);
        }
        let (din, rin) = (n + m, 2 * n + m);
        let (mut state, mut reward) = (0.0f64, 0.0f64);
        for j in 0..k {
            let (done, rest) = self.steps.split_at_mut(j);
            let st = &mut rest[0];
            let s_hat: &[T] = if j == 0 {
                &self.s_hat0
            } else {
                &done[j - 1].s_next
            };
            for v in [&mut st.sn, &mut st.s_next, &mut st.sn_next, &mut st.err_s] {
                ensure_len(v, c * n);
            }
            ensure_len(&mut st.d_in, c * din);
            ensure_len(&mut st.r_in, c * rin);
            ensure_len(&mut st.err_r, c);
            // norm(s^_j) is the previous step's norm(s^_{j+1})
            if j == 0 {
                p.obs.normalize_rows(&s_hat[..c * n], &mut st.sn[..c * n]);
            } else {
                st.sn[..c * n].copy_from_slice(&done[j - 1].sn_next[..c * n]);
            }
            for r in 0..c {
                let a = &w.actions[(r * k + j) * m..(r * k + j + 1) * m];
                let row = &mut st.d_in[r * din..(r + 1) * din];
                row[..n].copy_from_slice(&st.sn[r * n..(r + 1) * n]);
                row[n..].copy_from_slice(a);
            }
            p.d_shape.forward(p.d, &st.d_in, c, &mut st.d_tape);
            // s^_{j+1} = s^_j + denorm(D)
            let d_out = st.d_tape.output();
            for r in 0..c {
                for i in 0..n {
                    let d = d_out[r * n + i];
                    let delta = if p.delta.enabled {
                        d * p.delta.std[i] + p.delta.mean[i]
                    } else {
                        d
                    };
                    st.s_next[r * n + i] = s_hat[r * n + i] + delta;
                }
            }
            p.obs
                .normalize_rows(&st.s_next[..c * n], &mut st.sn_next[..c * n]);
            for r in 0..c {
                let a = &w.actions[(r * k + j) * m..(r * k + j + 1) * m];
                let row = &mut st.r_in[r * rin..(r + 1) * rin];
                row[..n].copy_from_slice(&st.sn[r * n..(r + 1) * n]);
                row[n..n + m].copy_from_slice(a);
                row[n + m..].copy_from_slice(&st.sn_next[r * n..(r + 1) * n]);
            }
            p.r_shape.forward(p.r, &st.r_in, c, &mut st.r_tape);
            let (mut sj, mut rj) = (0.0f64, 0.0f64);
            for r in 0..c {
                let real = &w.obs[r * (k + 1) * n + (j + 1) * n..r * (k + 1) * n + (j + 2) * n];
                for i in 0..n {
                    let diff = st.s_next[r * n + i] - real[i];
                    let e = if p.obs.enabled {
                        diff * p.obs.inv_std[i]
                    } else {
                        diff
                    };
                    st.err_s[r * n + i] = e;
                    sj += (e * e).to_f64();
                }
                let er = st.r_tape.output()[r] - w.rewards[r * k + j];
                st.err_r[r] = er;
                rj += (er * er).to_f64();
            }
            state += sj / c as f64;
            reward += rj / c as f64;
        }
        let (state, reward) = (state / k as f64, reward / k as f64);
        (state + alpha * reward, state, reward)
    }

    /// Adds the gradient of the last [`Unroll::loss`] with respect to D's and R's parameters
    /// to `g_d` and `g_r`: backpropagation through the unroll, last step first.
    pub fn backward(
        &mut self,
        p: &ModelView<'_, T>,
        w: &WindowView<'_, T>,
        alpha: f64,
        g_d: &mut [T],
        g_r: &mut [T],
    ) {
        let (c, k, n, m) = (self.rows, w.k, w.n, w.m);
        let (din, rin) = (n + m, 2 * n + m);
        let ck = T::from_f64((c * k) as f64);
        let two = T::ONE + T::ONE;
        let (ws, wr) = (two / ck, T::from_f64(alpha) * two / ck);
        for v in [&mut self.g_snext, &mut self.g_dout, &mut self.carry] {
            ensure_len(v, c * n);
        }
        ensure_len(&mut self.g_din, c * din);
        ensure_len(&mut self.g_rin, c * rin);
        ensure_len(&mut self.g_r, c);
        p.d_shape.transpose_weights(p.d, &mut self.d_t);
        p.r_shape.transpose_weights(p.r, &mut self.r_t);
        for j in (0..k).rev() {
            let st = &mut self.steps[j];
            // the reward head first: its input holds s^_{j+1} too
            for r in 0..c {
                self.g_r[r] = wr * st.err_r[r];
            }
            p.r_shape.backward_with(
                p.r,
                Some(&self.r_t),
                &st.r_in,
                &mut st.r_tape,
                &self.g_r,
                Some(&mut *g_r),
                Some(&mut self.g_rin[..c * rin]),
            );
            // dL/ds^_{j+1}: the state term, R's input norm(s^_{j+1}), and the steps after j
            for r in 0..c {
                let g = &mut self.g_snext[r * n..(r + 1) * n];
                g.copy_from_slice(&self.g_rin[r * rin + n + m..(r + 1) * rin]);
                p.obs.backward_row(&st.sn_next[r * n..(r + 1) * n], g);
                for i in 0..n {
                    let e = st.err_s[r * n + i];
                    let scale = if p.obs.enabled {
                        p.obs.inv_std[i]
                    } else {
                        T::ONE
                    };
                    g[i] += ws * e * scale;
                    if j + 1 < k {
                        g[i] += self.carry[r * n + i];
                    }
                }
            }
            // through the de-normalization into D's output
            for r in 0..c {
                for i in 0..n {
                    let g = self.g_snext[r * n + i];
                    self.g_dout[r * n + i] = if p.delta.enabled {
                        g * p.delta.std[i]
                    } else {
                        g
                    };
                }
            }
            let need_input = j > 0;
            p.d_shape.backward_with(
                p.d,
                Some(&self.d_t),
                &st.d_in,
                &mut st.d_tape,
                &self.g_dout,
                Some(&mut *g_d),
                need_input.then_some(&mut self.g_din[..c * din]),
            );
            if need_input {
                // dL/ds^_j: the residual path, and norm(s^_j) in both D's and R's inputs
                for r in 0..c {
                    let carry = &mut self.carry[r * n..(r + 1) * n];
                    for i in 0..n {
                        carry[i] = self.g_din[r * din + i] + self.g_rin[r * rin + i];
                    }
                    p.obs.backward_row(&st.sn[r * n..(r + 1) * n], carry);
                    for i in 0..n {
                        carry[i] += self.g_snext[r * n + i];
                    }
                }
            }
        }
    }
}
