#!/usr/bin/env bash
# Set up everything the project needs that is not committed, into .deps/ (git-ignored):
#   .deps/mujoco/{lib,include}   MuJoCo 3.17.0 shared library and headers, from the PyPI wheel
#   .deps/assets/                Gymnasium 1.4.0's MuJoCo model files (hopper.xml, walker2d_v5.xml, ...)
#   .deps/venv/                  Python venv with gymnasium==1.4.0 + mujoco==3.17.0 (parity reference),
#                                the Python client (clients/python) with grpcio-tools, and
#                                kubernetes-validate (the Kubernetes manifests' schema check)
#   .deps/parity/                traces recorded from Gymnasium, replayed bit for bit by `cargo test parity`
# Idempotent: each step leaves a stamp and is skipped when done, so it works offline afterwards.
# Usage: scripts/setup.sh [--no-python]   (--no-python skips the venv and the parity traces)
set -euo pipefail

MUJOCO_VERSION=3.17.0
GYMNASIUM_VERSION=1.4.0
# the schemas of Kubernetes 1.37 and earlier (`kubernetes-validate -k VERSION`)
K8S_VALIDATE_VERSION=1.37.0
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
DEPS="$ROOT/.deps"
WITH_PYTHON=1
for arg in "$@"; do
  case "$arg" in
    --no-python) WITH_PYTHON=0 ;;
    -h|--help) sed -n 2,9p "$0"; exit 0 ;;
    *) echo "setup: unknown argument '$arg' (try --help)" >&2; exit 2 ;;
  esac
done

say() { echo "setup: $*"; }
die() { echo "setup: error: $*" >&2; exit 1; }
stamp() { [ -f "$DEPS/.stamp-$1" ]; }
mark() { touch "$DEPS/.stamp-$1"; }

PYTHON="${PYTHON:-$(command -v python3 || true)}"
[ -n "$PYTHON" ] || die "python3 not found: it is needed to download the MuJoCo and Gymnasium wheels from PyPI"
mkdir -p "$DEPS"
WHEELS="$DEPS/wheels"

fetch_wheel() { # name==version [extra pip args...]
  local spec="$1"; shift
  mkdir -p "$WHEELS"
  if ! "$PYTHON" -m pip download --quiet --no-deps --only-binary=:all: -d "$WHEELS" "$@" "$spec" >"$DEPS/pip-download.log" 2>&1; then
    cat "$DEPS/pip-download.log" >&2
    die "could not fetch $spec from PyPI (see the pip output above); check the network or a pip index configuration"
  fi
}

# 1. MuJoCo shared library and headers.
if ! stamp mujoco-$MUJOCO_VERSION || [ ! -f "$DEPS/mujoco/lib/libmujoco.so.$MUJOCO_VERSION" ]; then
  say "fetching MuJoCo $MUJOCO_VERSION (PyPI wheel mujoco==$MUJOCO_VERSION, manylinux x86_64)"
  [ "$(uname -m)" = x86_64 ] || die "only x86_64 Linux is supported by this script (found $(uname -m))"
  fetch_wheel "mujoco==$MUJOCO_VERSION" --python-version 3.11 --platform manylinux_2_28_x86_64
  whl=$(ls "$WHEELS"/mujoco-$MUJOCO_VERSION-*.whl 2>/dev/null | head -n1)
  [ -n "$whl" ] || die "the mujoco==$MUJOCO_VERSION wheel was not found after download"
  tmp=$(mktemp -d)
  "$PYTHON" -m zipfile -e "$whl" "$tmp" || die "could not unpack $whl"
  [ -f "$tmp/mujoco/libmujoco.so.$MUJOCO_VERSION" ] || die "$whl holds no libmujoco.so.$MUJOCO_VERSION"
  rm -rf "$DEPS/mujoco"; mkdir -p "$DEPS/mujoco/lib"
  cp "$tmp/mujoco/libmujoco.so.$MUJOCO_VERSION" "$DEPS/mujoco/lib/"
  ln -sf "libmujoco.so.$MUJOCO_VERSION" "$DEPS/mujoco/lib/libmujoco.so"
  cp -r "$tmp/mujoco/include" "$DEPS/mujoco/include"
  rm -rf "$tmp"
  mark mujoco-$MUJOCO_VERSION
fi

# 2. Gymnasium's model files.
if ! stamp assets-$GYMNASIUM_VERSION || [ ! -f "$DEPS/assets/hopper.xml" ]; then
  say "fetching Gymnasium $GYMNASIUM_VERSION model files (PyPI wheel gymnasium==$GYMNASIUM_VERSION)"
  fetch_wheel "gymnasium==$GYMNASIUM_VERSION"
  whl=$(ls "$WHEELS"/gymnasium-$GYMNASIUM_VERSION-*.whl 2>/dev/null | head -n1)
  [ -n "$whl" ] || die "the gymnasium==$GYMNASIUM_VERSION wheel was not found after download"
  tmp=$(mktemp -d)
  "$PYTHON" -m zipfile -e "$whl" "$tmp" || die "could not unpack $whl"
  src="$tmp/gymnasium/envs/mujoco/assets"
  [ -f "$src/hopper.xml" ] || die "$whl holds no gymnasium/envs/mujoco/assets/hopper.xml"
  rm -rf "$DEPS/assets"; cp -r "$src" "$DEPS/assets"
  rm -rf "$tmp"
  mark assets-$GYMNASIUM_VERSION
fi

if [ "$WITH_PYTHON" = 1 ]; then
  # 3. The parity reference: Gymnasium + MuJoCo in a venv.
  VENV="$DEPS/venv"
  if ! stamp venv-$GYMNASIUM_VERSION-$MUJOCO_VERSION || [ ! -x "$VENV/bin/python" ]; then
    say "creating the parity venv (gymnasium==$GYMNASIUM_VERSION, mujoco==$MUJOCO_VERSION)"
    rm -rf "$VENV"
    "$PYTHON" -m venv "$VENV" || die "could not create a Python venv at $VENV (is python3-venv installed?)"
    if ! "$VENV/bin/python" -m pip install --quiet "gymnasium==$GYMNASIUM_VERSION" "mujoco==$MUJOCO_VERSION" \
        imageio packaging >"$DEPS/pip-install.log" 2>&1; then
      cat "$DEPS/pip-install.log" >&2
      die "could not install gymnasium==$GYMNASIUM_VERSION and mujoco==$MUJOCO_VERSION into $VENV from PyPI"
    fi
    mark venv-$GYMNASIUM_VERSION-$MUJOCO_VERSION
  fi

  # 4. The Python client (clients/python), installed as a user would, and the stub generator
  #    its test checks the committed stubs with. Reinstalled whenever the client changes.
  TOOLS_VERSION="$(cat "$ROOT/clients/python/GRPCIO_TOOLS_VERSION")"
  client_sum=$(cd "$ROOT/clients/python" && find pyproject.toml mscv_client -name '*.py' -o -name '*.toml' \
    | LC_ALL=C sort | xargs sha256sum | sha256sum | cut -c1-16)
  if ! stamp client-$client_sum-$TOOLS_VERSION; then
    say "installing the Python client (pip install ./clients/python) and grpcio-tools==$TOOLS_VERSION"
    if ! "$VENV/bin/python" -m pip install --quiet "grpcio-tools==$TOOLS_VERSION" "$ROOT/clients/python" \
        >"$DEPS/pip-client.log" 2>&1; then
      cat "$DEPS/pip-client.log" >&2
      die "could not install the Python client into $VENV"
    fi
    rm -rf "$ROOT/clients/python/build" "$ROOT"/clients/python/*.egg-info
    rm -f "$DEPS"/.stamp-client-*
    mark client-$client_sum-$TOOLS_VERSION
  fi

  # 5. The Kubernetes schemas for the manifests' offline check (tests/k8s.rs runs
  #    `kubernetes-validate --strict` on what `kubectl kustomize` builds; no cluster needed).
  if ! stamp k8s-validate-$K8S_VALIDATE_VERSION || [ ! -x "$VENV/bin/kubernetes-validate" ]; then
    say "installing kubernetes-validate==$K8S_VALIDATE_VERSION (the manifests' schema check)"
    if ! "$VENV/bin/python" -m pip install --quiet "kubernetes-validate==$K8S_VALIDATE_VERSION" \
        >"$DEPS/pip-k8s.log" 2>&1; then
      cat "$DEPS/pip-k8s.log" >&2
      die "could not install kubernetes-validate==$K8S_VALIDATE_VERSION into $VENV from PyPI"
    fi
    rm -f "$DEPS"/.stamp-k8s-validate-*
    mark k8s-validate-$K8S_VALIDATE_VERSION
  fi

  # 6. Parity traces. Re-recorded whenever the recorder changes.
  RECORDER="$ROOT/scripts/parity/record.py"
  sum=$(sha256sum "$RECORDER" | cut -c1-16)
  if ! stamp parity-$sum || [ ! -d "$DEPS/parity" ]; then
    say "recording parity traces from Gymnasium into .deps/parity"
    rm -rf "$DEPS/parity"
    "$VENV/bin/python" "$RECORDER" --out "$DEPS/parity" || die "recording parity traces failed"
    rm -f "$DEPS"/.stamp-parity-*
    mark parity-$sum
  fi
fi

say "done: MuJoCo $MUJOCO_VERSION in .deps/mujoco, model files in .deps/assets$([ "$WITH_PYTHON" = 1 ] && echo ', parity venv and traces in .deps/venv, .deps/parity')"
