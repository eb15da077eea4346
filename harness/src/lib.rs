//! Experiments and benchmarks built on the libraries, kept out of them:
//!
//! - [`table1`]: the Table 1 harness (`table1`): runs the `learner` binary next to it over a
//!   grid of tasks, algorithms and seeds, and writes the table and the curves.
//! - `src/bin/gradient-quality.rs`: the gradient's quality at fixed policies against an
//!   independent reference (results/cv-study).
//! - `src/bin/act-bench.rs`: `Act` throughput and latency against the learner's policy service
//!   in a second process (docs/bench-act.md).

pub mod table1;
