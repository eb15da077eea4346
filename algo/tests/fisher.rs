//! The analytic Fisher-vector product against a finite-difference Hessian of the mean KL.

// tests tweak a few fields of the default config, which reads better than struct updates
#![allow(clippy::field_reassign_with_default)]
// matrix algebra written with indices, as in the formulas
#![allow(clippy::needless_range_loop)]

mod common;

use candle_core::{DType, Tensor};
use common::{PlainPolicy, max_rel_err};
use mscv_algo::config::PolicyConfig;
use mscv_algo::fisher::Fisher;
use mscv_algo::nets::{Activation, DEVICE};
use mscv_algo::policy::GaussianPolicy;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Mean over rows of KL(pi_old || pi_theta), in plain f64 from the definition.
fn mean_kl(old: &PlainPolicy, new: &PlainPolicy, obs: &[Vec<f64>]) -> f64 {
    let mut total = 0.0;
    for s in obs {
        let (mo, mn) = (old.mean(s), new.mean(s));
        for i in 0..mo.len() {
            let (lo, ln) = (old.log_std[i], new.log_std[i]);
            total += ln - lo
                + ((2.0 * lo).exp() + (mo[i] - mn[i]).powi(2)) / (2.0 * (2.0 * ln).exp())
                - 0.5;
        }
    }
    total / obs.len() as f64
}

#[test]
fn fisher_vector_product_matches_a_finite_difference_hessian_of_the_mean_kl() {
    for (hidden, activation) in [
        (vec![5, 4], Activation::Tanh),
        (vec![], Activation::Tanh),
        (vec![6], Activation::Relu),
    ] {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let cfg = PolicyConfig {
            hidden: hidden.clone(),
            activation,
            output_gain: 1.0,
            log_std_init: -0.3,
            normalize_obs: false,
            ..PolicyConfig::default()
        };
        let policy = GaussianPolicy::new(&cfg, 3, 2, DType::F64, &mut rng).unwrap();
        let mut theta = policy.flat().unwrap();
        let dim = theta.len();
        // a log_std that is not all equal
        theta[dim - 2] = -0.1;
        theta[dim - 1] = -0.7;
        policy.set_flat(&theta).unwrap();
        let obs: Vec<Vec<f64>> = (0..7)
            .map(|_| (0..3).map(|_| rng.random_range(-1.5..1.5)).collect())
            .collect();
        let flat_obs: Vec<f64> = obs.concat();
        let x = Tensor::from_vec(flat_obs, (7, 3), &DEVICE).unwrap();
        let fisher = Fisher::new(&policy, &x).unwrap();

        // the full Hessian of theta -> mean KL(pi_old || pi_theta) at theta_old, by second-order
        // central differences of KL values only
        let old = PlainPolicy::new(&policy, &theta);
        let kl = |t: &[f64]| mean_kl(&old, &PlainPolicy::new(&policy, t), &obs);
        let h = 1e-4;
        let mut hess = vec![vec![0.0; dim]; dim];
        let mut t = theta.clone();
        for i in 0..dim {
            for j in i..dim {
                let mut f = |di: f64, dj: f64| {
                    t[i] += di;
                    t[j] += dj;
                    let v = kl(&t);
                    t[i] -= di;
                    t[j] -= dj;
                    v
                };
                let v = (f(h, h) - f(h, -h) - f(-h, h) + f(-h, -h)) / (4.0 * h * h);
                hess[i][j] = v;
                hess[j][i] = v;
            }
        }
        // F applied to every basis vector and to random vectors
        let mut worst: f64 = 0.0;
        let scale = hess.iter().flatten().map(|x| x.abs()).fold(0.0, f64::max);
        for i in 0..dim {
            let mut e = vec![0.0; dim];
            e[i] = 1.0;
            let col = fisher.product(&e).unwrap();
            for j in 0..dim {
                worst = worst.max((col[j] - hess[j][i]).abs() / scale);
            }
        }
        for _ in 0..3 {
            let v: Vec<f64> = (0..dim).map(|_| rng.random_range(-1.0..1.0)).collect();
            let fv = fisher.product(&v).unwrap();
            let hv: Vec<f64> = (0..dim)
                .map(|j| (0..dim).map(|i| hess[j][i] * v[i]).sum())
                .collect();
            worst = worst.max(max_rel_err(&fv, &hv));
        }
        println!(
            "hidden {hidden:?} {activation:?}: {dim} parameters, max relative error of F vs the KL Hessian {worst:.2e}"
        );
        assert!(worst < 1e-6, "Fisher off by {worst}");
    }
}
