#!/usr/bin/env bash
# Builds the cluster's image with no container registry:
#   1. a Debian bookworm base image, made with debootstrap from Debian's package archive and
#      loaded with `docker import` (skipped when the image exists, or with --base IMAGE);
#   2. the binaries (the cluster's processes, the grpc-health probe and the table1 harness),
#      built here by cargo (scripts/setup.sh must have run);
#   3. the image: deploy/Dockerfile on a context staged in a temporary folder (binaries, the
#      MuJoCo library, the model files);
#   4. deploy/.env with a fresh random MSCV_TOKEN, unless the file exists.
#
# Usage: deploy/build-images.sh [--profile release|dev] [--bin-dir DIR] [--base IMAGE] [--tag IMAGE]
#   --profile  cargo profile of the binaries (default release; dev is optimized too)
#   --bin-dir  take the binaries from DIR instead of building them (the tests pass the folder
#              `cargo test` built them in)
#   --base     base image; default mscv-base:bookworm, made here when missing. With access to
#              the public registry, `--base debian:bookworm-slim` works the same way.
#   --tag      the image's name (default mscv:latest)
#   --no-env-file  do not write deploy/.env (the tests pass their own token)
set -euo pipefail

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
profile=release
base=mscv-base:bookworm
tag=mscv:latest
bin_dir=
env_file_wanted=1
while [[ $# -gt 0 ]]; do
    case "$1" in
        --profile) profile="$2"; shift 2 ;;
        --base) base="$2"; shift 2 ;;
        --bin-dir) bin_dir="$2"; shift 2 ;;
        --no-env-file) env_file_wanted=; shift ;;
        --tag) tag="$2"; shift 2 ;;
        -h|--help) sed -n '2,18p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
        *) echo "build-images: unknown argument $1 (see --help)" >&2; exit 2 ;;
    esac
done
say() { printf 'build-images: %s\n' "$*" >&2; }
die() { say "$*"; exit 1; }

command -v docker >/dev/null || die "docker is not installed"
docker info >/dev/null 2>&1 || die "the Docker engine does not answer (is it running, may this user use it?)"

# 1. the base image
if docker image inspect "$base" >/dev/null 2>&1; then
    say "base image $base is present"
elif [[ "$base" == mscv-base:* ]]; then
    suite="${base#mscv-base:}"
    command -v debootstrap >/dev/null || {
        [[ $(id -u) -eq 0 ]] || die "debootstrap is missing: apt-get install debootstrap (as root)"
        say "installing debootstrap"
        apt-get install -y -q debootstrap >/dev/null
    }
    [[ $(id -u) -eq 0 ]] || die "making $base needs root (debootstrap); or pass --base IMAGE"
    # the mirror apt already uses, so that a machine that reaches only its configured archive
    # still works
    mirror="$( (grep -rhoE '^(URIs:|deb) +https?://[^ ]+' /etc/apt/sources.list /etc/apt/sources.list.d/ 2>/dev/null || true) \
        | awk '{print $2}' | grep -E '/debian/?$' | head -n1 || true)"
    mirror="${mirror:-http://deb.debian.org/debian}"
    rootfs="$(mktemp -d)"
    trap 'rm -rf "$rootfs"' EXIT
    say "making $base: debootstrap --variant=minbase $suite from $mirror"
    debootstrap --variant=minbase "$suite" "$rootfs" "$mirror" >"$rootfs.log" 2>&1 \
        || { tail -n 20 "$rootfs.log" >&2; die "debootstrap failed (log above)"; }
    rm -f "$rootfs.log"
    # apt's caches and lists are of no use in the image
    rm -rf "$rootfs"/var/cache/apt/archives/*.deb "$rootfs"/var/lib/apt/lists/*
    tar -C "$rootfs" -c . | docker import -c 'CMD ["/bin/bash"]' - "$base" >/dev/null
    rm -rf "$rootfs"
    trap - EXIT
    say "base image $base made"
else
    die "base image $base is not present and cannot be pulled here: docker pull it, or use the default"
fi

# 2. the binaries
[[ -e "$root/.deps/mujoco/lib" ]] || die "MuJoCo is missing: run scripts/setup.sh first"
# table1 runs one run of a grid per container (deploy/swarm/grid.yml, deploy/k8s/grid) and
# starts `learner` beside itself
bins=(learner replay model-trainer actor policy-server grpc-health table1)
if [[ -n "$bin_dir" ]]; then
    out="$bin_dir"
    for b in "${bins[@]}"; do
        [[ -x "$out/$b" ]] || die "$out/$b is missing (--bin-dir must hold ${bins[*]})"
    done
else
    target_dir="${CARGO_TARGET_DIR:-$root/target}"
    case "$profile" in
        dev|debug) profile=dev; out="$target_dir/debug" ;;
        *) out="$target_dir/$profile" ;;
    esac
    say "building ${bins[*]} (profile $profile)"
    (cd "$root" && cargo build --locked --workspace --profile "$profile" "${bins[@]/#/--bin=}")
fi

# 3. the image
ctx="$(mktemp -d)"
trap 'rm -rf "$ctx"' EXIT
mkdir -p "$ctx/bin" "$ctx/lib" "$ctx/assets"
for b in "${bins[@]}"; do cp "$out/$b" "$ctx/bin/"; done
# debug info is most of a binary's size and of no use in a container
if command -v strip >/dev/null; then strip --strip-debug "$ctx"/bin/*; fi
cp -P "$root"/.deps/mujoco/lib/libmujoco.so* "$ctx/lib/"
cp -r "$root"/.deps/assets/. "$ctx/assets/"
cp "$root/deploy/Dockerfile" "$ctx/"
say "building image $tag on $base"
docker build -q --build-arg "BASE=$base" -t "$tag" "$ctx" >/dev/null
rm -rf "$ctx"
say "image $tag built ($(docker image inspect -f '{{.Size}}' "$tag" | awk '{printf "%.0f MB", $1/1e6}'))"

# 4. the token
env_file="$root/deploy/.env"
if [[ -n "$env_file_wanted" && ! -e "$env_file" ]]; then
    token="$(head -c 24 /dev/urandom | od -An -tx1 | tr -d ' \n')"
    (umask 077 && printf 'MSCV_TOKEN=%s\n' "$token" >"$env_file")
    say "wrote $env_file with a new MSCV_TOKEN (docker compose reads it from deploy/)"
fi
say "done: cd deploy && docker compose up"
