//! Experiments and benchmarks built on the libraries, kept out of them:
//!
//! - [`table1`]: the Table 1 harness (`table1`): runs the `learner` binary next to it over a
//!   grid of tasks, algorithms and seeds, and writes the table and the curves.
//! - `src/bin/gradient-quality.rs`: the gradient's quality at fixed policies against an
//!   independent reference (results/cv-study).
//! - `src/bin/act-bench.rs`: `Act` throughput and latency against the learner's policy service
//!   in a second process (docs/bench-act.md).
//! - [`env_bench`] and `src/bin/env-bench.rs`: environment steps per second against raw MuJoCo
//!   stepping and Gymnasium (docs/bench-envs.md).
//! - `src/bin/transport-bench/`: segments over iceoryx2 against gRPC `Insert` into the replay
//!   service (docs/bench-transport.md).
//! - `src/bin/scale-bench/`: N synthetic actors into one replay process over both transports
//!   (and gRPC with TLS), then real actors over shared memory against gRPC with TLS
//!   (docs/bench-scale.md).
//! - [`hostile`]: the attacks of hostile clients on a training cluster, each saying how its
//!   calls were answered (tests/hostile.rs, `hostile-bench`).
//! - [`segment_bench`]: the segments and the machine report those two share.
//! - `src/bin/learner-bench.rs`: the learner's and the model trainer's steps, the hand-written
//!   kernels against candle's autograd (docs/bench-learner.md, docs/bench-kernels.md).

pub mod env_bench;
pub mod hostile;
pub mod poison;
pub mod segment_bench;
pub mod table1;
