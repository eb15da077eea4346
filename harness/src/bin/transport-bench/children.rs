//! Starting this binary again as the actor side of a phase, and collecting what it printed
//! once it exits.
//!
//! Process plumbing shared by the shared-memory and gRPC phases, kept out of them so that
//! each phase reads as what it measures.

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};

use crate::{Args, Error};

/// Starts an actor-side process of this binary with `role` and `extra` flags.
pub(crate) fn spawn_self(role: &str, extra: &[String]) -> Result<std::process::Child, Error> {
    Ok(Command::new(std::env::current_exe()?)
        .args(["--role", role])
        .args(extra)
        .stdout(Stdio::piped())
        .spawn()?)
}

pub(crate) fn spawn_publisher(
    args: &Args,
    phase: &str,
    segments: usize,
) -> Result<std::process::Child, Error> {
    spawn_self(
        "publisher",
        &[
            "--run".into(),
            args.run.clone(),
            "--prefix".into(),
            args.prefix.clone(),
            "--phase".into(),
            phase.into(),
            "--segments".into(),
            segments.to_string(),
            "--rate".into(),
            args.rate.to_string(),
            "--subscriber-buffer".into(),
            args.subscriber_buffer.to_string(),
        ],
    )
}

/// Waits for an actor-side process and returns its stdout lines.
pub(crate) fn finish_child(mut child: std::process::Child) -> Result<Vec<String>, Error> {
    let stdout = child.stdout.take().ok_or("no child stdout")?;
    let lines: Vec<String> = BufReader::new(stdout)
        .lines()
        .map_while(Result::ok)
        .collect();
    let status = child.wait()?;
    if !status.success() {
        return Err(format!("actor-side process failed: {status}").into());
    }
    Ok(lines)
}

pub(crate) fn finish_publisher(child: std::process::Child) -> Result<String, Error> {
    Ok(finish_child(child)?
        .into_iter()
        .find(|l| l.starts_with("sent "))
        .unwrap_or_default())
}
