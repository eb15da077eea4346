#!/usr/bin/env bash
# The project's test command: set up (idempotent), check formatting and lints, run every test.
# Exits non-zero on the first failure.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"

scripts/setup.sh

echo "test: cargo fmt --check"
cargo fmt --all -- --check

echo "test: cargo clippy"
cargo clippy --workspace --all-targets --locked -- -D warnings

echo "test: cargo test"
cargo test --workspace --locked

# The compose cluster in real containers (tests/docker.rs). It needs a Docker engine; without
# one it is skipped with a notice, unless MSCV_REQUIRE_DOCKER is set (CI sets it).
if docker info >/dev/null 2>&1 || [[ -n "${MSCV_REQUIRE_DOCKER:-}" ]]; then
    echo "test: docker compose cluster"
    # --workspace: the same feature set as the run above, so nothing is rebuilt
    cargo test --workspace --locked --test docker -- --ignored --nocapture
    # the swarm stack and a table1 grid as a swarm job on a single-node swarm (tests/swarm.rs;
    # it initializes one only if none is active, and leaves the engine as it found it)
    echo "test: docker swarm stack and grid"
    cargo test --workspace --locked --test swarm -- --ignored --nocapture
else
    echo "test: SKIPPED the docker compose and swarm tests: no Docker engine answers 'docker info'"
fi
