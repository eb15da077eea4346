use candle_core::DType;
use mscv_algo::data::{synthetic_batch, transitions_from_batch, windows_from_batch};
use mscv_algo::policy::PolicyDensity;
use mscv_algo::{AlgoConfig, Learner, ModelTrainer, ValueTrainer};
fn main() {
    let cfg = AlgoConfig::default();
    let learner = Learner::new(cfg.clone(), 11, 3, 0).unwrap();
    let batch = synthetic_batch(learner.policy(), 0, 5000, 7).unwrap();
    let mut wb = windows_from_batch(&batch, 4);
    wb.obs.truncate(256 * 5 * 11);
    wb.actions.truncate(256 * 4 * 3);
    wb.rewards.truncate(256 * 4);
    let mut m = ModelTrainer::new(&cfg, 11, 3, DType::F32, 1).unwrap();
    let which = std::env::args().nth(1).unwrap_or("model".into());
    if which == "model" {
        for _ in 0..200 {
            m.train_step(&wb).unwrap();
        }
    } else {
        let all = transitions_from_batch(&batch);
        let tb = all.chunks(256).next().unwrap();
        let d = PolicyDensity::from_policy(learner.policy()).unwrap();
        let mut v = ValueTrainer::new(&cfg, 11, DType::F32, 2).unwrap();
        for _ in 0..5000 {
            v.train_step(&tb, &d).unwrap();
        }
    }
}
