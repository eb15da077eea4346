#!/usr/bin/env bash
# The project's test command: set up (idempotent), check formatting and lints, run every test.
# Exits non-zero on the first failure.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"

scripts/setup.sh

echo "test: cargo fmt --check"
cargo fmt --all -- --check

# in the release profile too: it reuses that build's build-script outputs and proc macros
echo "test: cargo clippy --release"
cargo clippy --release --workspace --all-targets --locked -- -D warnings

# Every test, the Docker ones included: the compose cluster in real containers (tests/docker.rs)
# and the swarm stack and a table1 grid as a swarm job on a single-node swarm (tests/swarm.rs; it
# initializes one only if none is active and leaves the engine as it found it). Without a Docker
# engine those say so and pass, unless MSCV_REQUIRE_DOCKER is set (CI sets it); MSCV_SKIP_DOCKER=1
# leaves them out on purpose. The same for the network-namespace test and MSCV_REQUIRE_NETNS.
if ! docker info >/dev/null 2>&1 && [[ -z "${MSCV_REQUIRE_DOCKER:-}" ]]; then
    echo "test: no Docker engine answers 'docker info': the docker compose and swarm tests will skip"
fi
# iceoryx2's management files of the default prefix that exist before the tests are someone
# else's (a cluster running here): only those the tests create are removed afterwards
globals_before="$(ls /dev/shm/iox2_*global_mgmt 2>/dev/null || true)"
# The release profile, the one the README's run command builds: after that command only the
# tests themselves compile (docs/BUILD.md)
echo "test: cargo test --release"
cargo test --workspace --locked --release

# iceoryx2 leaves a management file per resource prefix in /dev/shm, and a killed process its
# segments: the tests' own prefixes (iox2_<family><pid>...) go once their process is gone
for f in /dev/shm/iox2_{rs,mt,ac,bs}[0-9]*; do
    [[ -e "$f" ]] || continue
    pid="${f#/dev/shm/iox2_??}"
    pid="${pid%%[!0-9]*}"
    if [[ -n "$pid" && ! -e "/proc/$pid" ]]; then rm -f "$f"; fi
done
for f in /dev/shm/iox2_*global_mgmt; do
    [[ -e "$f" ]] || continue
    if ! grep -qxF "$f" <<<"$globals_before"; then rm -f "$f"; fi
done
left=$(ls /dev/shm 2>/dev/null | grep -cE '^iox2_(rs|mt|ac|bs)[0-9]|global_mgmt$' || true)
echo "test: iceoryx2 files of test prefixes and management files in /dev/shm now: $left"
