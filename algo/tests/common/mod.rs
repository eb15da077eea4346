//! Plain f64 re-implementations of the networks, written from ALGORITHM.md and independent
//! of the candle graphs they check, plus small builders shared by the tests.
#![allow(dead_code, clippy::needless_range_loop)]

use candle_core::DType;
use mscv_algo::model::DynamicsModel;
use mscv_algo::nets::{Activation, Mlp};
use mscv_algo::normalizer::RunningNorm;
use mscv_algo::policy::GaussianPolicy;
use mscv_algo::value::ValueFunction;
use mscv_types::{Batch, StepEnd};

pub fn act(a: Activation, z: f64) -> f64 {
    match a {
        Activation::Tanh => z.tanh(),
        Activation::Relu => z.max(0.0),
        Activation::Square => z * z,
    }
}

/// An MLP as f64 arrays: `[in, out]` row-major weights, as the crate stores them.
#[derive(Clone, Debug)]
pub struct PlainMlp {
    pub sizes: Vec<usize>,
    pub act: Activation,
    pub layers: Vec<(Vec<f64>, Vec<f64>)>,
}

impl PlainMlp {
    pub fn from_mlp(m: &Mlp) -> Self {
        let vars = m.vars();
        let v: Vec<Vec<f64>> = vars
            .iter()
            .map(|v| {
                v.as_tensor()
                    .to_dtype(DType::F64)
                    .unwrap()
                    .flatten_all()
                    .unwrap()
                    .to_vec1()
                    .unwrap()
            })
            .collect();
        PlainMlp {
            sizes: m.sizes().to_vec(),
            act: m.activation(),
            layers: v.chunks(2).map(|c| (c[0].clone(), c[1].clone())).collect(),
        }
    }

    pub fn from_dense(m: &mscv_algo::dense::DenseMlp) -> Self {
        let shape = &m.shape;
        PlainMlp {
            sizes: m.sizes().to_vec(),
            act: shape.activation(),
            layers: (0..shape.layers())
                .map(|l| {
                    let f =
                        |r: std::ops::Range<usize>| m.params[r].iter().map(|&x| x as f64).collect();
                    (f(shape.weight(l)), f(shape.bias(l)))
                })
                .collect(),
        }
    }

    /// Reads the layers from the front of `flat`; returns the net and the rest.
    pub fn from_flat<'a>(sizes: &[usize], act: Activation, flat: &'a [f64]) -> (Self, &'a [f64]) {
        let mut rest = flat;
        let mut layers = Vec::new();
        for w in sizes.windows(2) {
            let (i, o) = (w[0], w[1]);
            layers.push((rest[..i * o].to_vec(), rest[i * o..i * o + o].to_vec()));
            rest = &rest[i * o + o..];
        }
        (
            PlainMlp {
                sizes: sizes.to_vec(),
                act,
                layers,
            },
            rest,
        )
    }

    pub fn forward(&self, x: &[f64]) -> Vec<f64> {
        let mut h = x.to_vec();
        let last = self.layers.len() - 1;
        for (l, (w, b)) in self.layers.iter().enumerate() {
            let (i, o) = (self.sizes[l], self.sizes[l + 1]);
            let mut y = b.clone();
            for k in 0..i {
                for j in 0..o {
                    y[j] += h[k] * w[k * o + j];
                }
            }
            if l < last {
                y.iter_mut().for_each(|v| *v = act(self.act, *v));
            }
            h = y;
        }
        h
    }
}

#[derive(Clone, Debug)]
pub struct PlainNorm {
    pub enabled: bool,
    pub clip: f64,
    pub mean: Vec<f64>,
    pub std: Vec<f64>,
}

impl PlainNorm {
    pub fn new(n: &RunningNorm) -> Self {
        PlainNorm {
            enabled: n.enabled,
            clip: n.clip,
            mean: n.mean().to_vec(),
            std: n.std(),
        }
    }
    pub fn apply(&self, x: &[f64]) -> Vec<f64> {
        if !self.enabled {
            return x.to_vec();
        }
        x.iter()
            .zip(&self.mean)
            .zip(&self.std)
            .map(|((x, m), s)| ((x - m) / s).clamp(-self.clip, self.clip))
            .collect()
    }
    pub fn denorm(&self, y: &[f64]) -> Vec<f64> {
        if !self.enabled {
            return y.to_vec();
        }
        y.iter()
            .zip(&self.mean)
            .zip(&self.std)
            .map(|((y, m), s)| y * s + m)
            .collect()
    }
}

/// pi_theta for a flat theta, in `GaussianPolicy::vars` order.
#[derive(Clone, Debug)]
pub struct PlainPolicy {
    pub mu: PlainMlp,
    pub log_std: Vec<f64>,
    pub norm: PlainNorm,
}

impl PlainPolicy {
    pub fn new(p: &GaussianPolicy, theta: &[f64]) -> Self {
        let (mu, rest) = PlainMlp::from_flat(p.mu().sizes(), p.mu().activation(), theta);
        assert_eq!(rest.len(), p.act_dim());
        PlainPolicy {
            mu,
            log_std: rest.to_vec(),
            norm: PlainNorm::new(&p.obs_norm),
        }
    }
    pub fn mean(&self, s: &[f64]) -> Vec<f64> {
        self.mu.forward(&self.norm.apply(s))
    }
    pub fn action(&self, s: &[f64], eps: &[f64]) -> Vec<f64> {
        self.mean(s)
            .iter()
            .zip(eps)
            .zip(&self.log_std)
            .map(|((m, e), l)| m + l.exp() * e)
            .collect()
    }
    pub fn log_prob(&self, s: &[f64], a: &[f64]) -> f64 {
        let mu = self.mean(s);
        let mut lp = 0.0;
        for i in 0..a.len() {
            let z = (a[i] - mu[i]) / self.log_std[i].exp();
            lp += -0.5 * z * z - self.log_std[i] - 0.5 * (2.0 * std::f64::consts::PI).ln();
        }
        lp
    }
}

#[derive(Clone, Debug)]
pub struct PlainModel {
    pub d: PlainMlp,
    pub r: PlainMlp,
    pub obs: PlainNorm,
    pub delta: PlainNorm,
}

impl PlainModel {
    pub fn new(m: &DynamicsModel) -> Self {
        PlainModel {
            d: PlainMlp::from_dense(m.delta_net()),
            r: PlainMlp::from_dense(m.reward_net()),
            obs: PlainNorm::new(&m.obs_norm),
            delta: PlainNorm::new(&m.delta_norm),
        }
    }
    /// s' = s + denorm(D([norm(s), a])), r = R([norm(s), a, norm(s')]).
    pub fn step(&self, s: &[f64], a: &[f64]) -> (Vec<f64>, f64) {
        let sn = self.obs.apply(s);
        let mut x = sn.clone();
        x.extend_from_slice(a);
        let d = self.delta.denorm(&self.d.forward(&x));
        let s2: Vec<f64> = s.iter().zip(&d).map(|(a, b)| a + b).collect();
        x.extend(self.obs.apply(&s2));
        let r = self.r.forward(&x)[0];
        (s2, r)
    }
}

#[derive(Clone, Debug)]
pub struct PlainValue {
    pub net: PlainMlp,
    pub norm: PlainNorm,
    pub scale: f64,
    pub shift: f64,
}

impl PlainValue {
    pub fn new(v: &ValueFunction) -> Self {
        let (scale, shift) = v.output_affine();
        PlainValue {
            net: PlainMlp::from_dense(v.net()),
            norm: PlainNorm::new(&v.obs_norm),
            scale,
            shift,
        }
    }
    pub fn v(&self, s: &[f64]) -> f64 {
        self.net.forward(&self.norm.apply(s))[0] * self.scale + self.shift
    }
}

pub fn row(v: &[f32], t: usize, d: usize) -> Vec<f64> {
    v[t * d..(t + 1) * d].iter().map(|&x| x as f64).collect()
}

/// c(s) of a smoothed termination rule, straight from its definition.
pub fn soft_alive(bounds: &[mscv_algo::config::HealthyBound], s: &[f64]) -> f64 {
    let sig = |u: f64| 1.0 / (1.0 + (-u).exp());
    bounds
        .iter()
        .map(|b| {
            let x = s[b.index];
            b.lo.map_or(1.0, |lo| sig((x - lo) / b.width))
                * b.hi.map_or(1.0, |hi| sig((hi - x) / b.width))
        })
        .product()
}

/// Q-bar^(1)_t as each `EpisodeEnd` defines it (one imagined step needs no later noise):
/// r'_0 plus gamma V(s'_1), the bootstrap dropped where the spec's first reading says so
/// and weighted by c(s'_1) for a continuation.
#[allow(clippy::too_many_arguments)]
pub fn qbar1_reference(
    b: &Batch,
    t: usize,
    gamma: f64,
    end: mscv_algo::config::EpisodeEnd,
    bounds: &[mscv_algo::config::HealthyBound],
    first: &PlainPolicy,
    model: &PlainModel,
    value: &PlainValue,
) -> f64 {
    use mscv_algo::config::EpisodeEnd;
    let (n, m) = (b.obs_dim, b.act_dim);
    let left = b.steps_left()[t];
    let terminated = left == 1 && b.ends[t].terminated;
    let s = row(&b.obs, t, n);
    let a = first.action(&s, &row(&b.noise, t, m));
    let (s2, r) = model.step(&s, &a);
    let boot = gamma * value.v(&s2);
    r + match end {
        EpisodeEnd::Realized if terminated => 0.0,
        EpisodeEnd::Continuation => soft_alive(bounds, &s2) * boot,
        _ => boot,
    }
}

/// Q-bar^(k)_t straight from ALGORITHM.md step 2: the first action from `first`, every
/// later one from `later`, with the batch's recorded eps.
#[allow(clippy::too_many_arguments)]
pub fn qbar_reference(
    b: &Batch,
    t: usize,
    k: usize,
    gamma: f64,
    first: &PlainPolicy,
    later: &PlainPolicy,
    model: &PlainModel,
    value: &PlainValue,
) -> f64 {
    let (n, m) = (b.obs_dim, b.act_dim);
    let left = b.steps_left()[t];
    let kk = k.min(left);
    let terminated = b.ends[t + left - 1].terminated;
    let mut s = row(&b.obs, t, n);
    let mut a = first.action(&s, &row(&b.noise, t, m));
    let mut q = 0.0;
    for j in 0..kk {
        let (s2, r) = model.step(&s, &a);
        q += gamma.powi(j as i32) * r;
        if j + 1 < kk {
            a = later.action(&s2, &row(&b.noise, t + j + 1, m));
        }
        s = s2;
    }
    if !(kk == left && terminated) {
        q += gamma.powi(kk as i32) * value.v(&s);
    }
    q
}

/// A small batch with every kind of trajectory end: a termination, a time-limit truncation,
/// a cut segment; actions and log-densities from `policy`.
pub fn mixed_batch(policy: &GaussianPolicy, lengths: &[(usize, bool)], seed: u64) -> Batch {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let (n, m) = (policy.obs_dim(), policy.act_dim());
    let theta = policy.flat().unwrap();
    let plain = PlainPolicy::new(policy, &theta);
    let mut b = Batch::new(0, n, m);
    for &(len, terminated) in lengths {
        let mut s: Vec<f64> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
        for j in 0..len {
            let eps: Vec<f64> = (0..m)
                .map(|_| rng.sample(rand_distr::StandardNormal))
                .collect();
            let a = plain.action(&s, &eps);
            b.obs.extend(s.iter().map(|&x| x as f32));
            b.noise.extend(eps.iter().map(|&x| x as f32));
            b.actions.extend(a.iter().map(|&x| x as f32));
            b.logp.push(plain.log_prob(&s, &a) as f32);
            b.rewards.push(rng.random_range(-1.0..1.0));
            s = s
                .iter()
                .enumerate()
                .map(|(i, x)| 0.9 * x + 0.3 * a[i % m] + 0.1)
                .collect();
            let last = j + 1 == len;
            b.ends.push(StepEnd {
                boundary: last,
                terminated: last && terminated,
            });
            if last {
                b.bootstrap_obs.extend(s.iter().map(|&x| x as f32));
            }
        }
    }
    // the f32 rounding of obs and actions is what the learner sees; recompute logp on it
    let bf = b.clone();
    for t in 0..b.len() {
        b.logp[t] = plain.log_prob(&row(&bf.obs, t, n), &row(&bf.actions, t, m)) as f32;
    }
    b
}

/// Central differences of `f` at `x`, one coordinate at a time.
pub fn gradient_fd(f: &mut dyn FnMut(&[f64]) -> f64, x: &[f64], h: f64) -> Vec<f64> {
    let mut g = vec![0.0; x.len()];
    let mut y = x.to_vec();
    for i in 0..x.len() {
        y[i] = x[i] + h;
        let fp = f(&y);
        y[i] = x[i] - h;
        let fm = f(&y);
        y[i] = x[i];
        g[i] = (fp - fm) / (2.0 * h);
    }
    g
}

pub fn max_rel_err(a: &[f64], b: &[f64]) -> f64 {
    let scale = b.iter().map(|x| x.abs()).fold(0.0, f64::max).max(1e-12);
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
        / scale
}
