//! Measures environment throughput and writes the markdown table of `docs/bench-envs.md`.
//!
//! `cargo run --release -p mscv-harness --bin env-bench -- --out docs/bench-envs.md`
//! Options: `--out PATH`, `--tasks Hopper-v5,Ant-v5`, `--seconds S` (one round),
//! `--rounds N`, `--envs N` (VecEnv size), `--python PATH` or `--no-python`.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use mscv_envs::EnvId;
use mscv_harness::env_bench::{BenchOptions, Machine, load_average, markdown, measure_task};

fn parse(args: &[String]) -> Result<(BenchOptions, Option<PathBuf>), String> {
    let mut options = BenchOptions::default();
    let mut out = None;
    let mut it = args.iter();
    while let Some(flag) = it.next() {
        let mut value = || it.next().ok_or(format!("{flag} needs a value"));
        match flag.as_str() {
            "--out" => out = Some(PathBuf::from(value()?)),
            "--tasks" => {
                options.tasks = value()?
                    .split(',')
                    .map(|id| id.parse::<EnvId>().map_err(|e| e.to_string()))
                    .collect::<Result<_, _>>()?
            }
            "--seconds" => {
                let s: f64 = value()?.parse().map_err(|_| "--seconds needs a number")?;
                options.round = Duration::from_secs_f64(s);
            }
            "--rounds" => {
                options.rounds = value()?.parse().map_err(|_| "--rounds needs a count")?
            }
            "--envs" => options.vec_envs = value()?.parse().map_err(|_| "--envs needs a count")?,
            "--python" => options.python = Some(PathBuf::from(value()?)),
            "--no-python" => options.python = None,
            other => return Err(format!("unknown argument '{other}'")),
        }
    }
    Ok((options, out))
}

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (options, out) = match parse(&args) {
        Ok(parsed) => parsed,
        Err(msg) => {
            eprintln!("env-bench: {msg}");
            return ExitCode::from(2);
        }
    };
    let machine = Machine::describe();
    eprintln!(
        "env-bench: {} CPUs ({}), load {}",
        machine.cpus, machine.cpu_model, machine.load
    );
    let mut rates = Vec::new();
    for &id in &options.tasks {
        match measure_task(id, &options) {
            Ok(r) => {
                eprintln!(
                    "env-bench: {id}: bound {:.0}/s, ours {:.0}/s ({:.3}), best {:.0}/s, gymnasium {:?}, vec {:.0}/s -> {:.0}/s",
                    r.bound,
                    r.env_interleaved,
                    r.fraction_of_bound,
                    r.env,
                    r.gymnasium,
                    r.vec_1,
                    r.vec_2
                );
                rates.push(r);
            }
            Err(err) => {
                eprintln!("env-bench: {id}: {err}");
                return ExitCode::FAILURE;
            }
        }
    }
    let command = format!(
        "cargo run{} -p mscv-harness --bin env-bench -- {}",
        // the dev profile is optimized too, so the report must say which one ran
        if cfg!(debug_assertions) {
            ""
        } else {
            " --release"
        },
        args.join(" ")
    );
    let report = markdown(
        &rates,
        &options,
        &machine,
        &load_average(),
        command.trim_end(),
    );
    print!("{report}");
    if let Some(path) = out
        && let Err(err) = std::fs::write(&path, &report)
    {
        eprintln!("env-bench: could not write {}: {err}", path.display());
        return ExitCode::FAILURE;
    }
    ExitCode::SUCCESS
}
