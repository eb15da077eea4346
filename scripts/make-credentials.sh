#!/usr/bin/env bash
# Makes a full set of credentials for a cluster whose processes run apart (containers, machines):
# one token per role, and the files servers check them with (digests, so that a server can check
# a token it could not present). Give each process only its own files:
#
#   learner        learner.token                      (--token-file)
#   model trainer  trainer.token, learner.sha256      (--token-file, --learner-token-file)
#   replay         learner.sha256, trainer.sha256,    (--learner-token-file, --trainer-token-file,
#                  actor.tokens                        --actor-tokens-file)
#   actors         actor.token                        (--token-file), with an --actor-id in --actor-ids
#   every process  read.token, with --read                (--read-token-file; closes the reads)
#
# Usage: scripts/make-credentials.sh DIR [--actor-ids IDS] [--read] [--force]
#   --actor-ids IDS  the actor ids actor.token may insert under: 7, 0-63 or * (default 0-999)
#   --read           also make read.token (Act, WatchPolicy, Status, Stats need a credential)
#   --force          replace the tokens of an existing DIR (default: keep them, refresh the rest)
# Files are 0600 in a 0700 folder. Tokens: 32 random bytes as hex (openssl or /dev/urandom).
set -euo pipefail

usage() { sed -n 2,16p "$0"; }
die() { echo "make-credentials: error: $*" >&2; exit 2; }

DIR=""
IDS="0-999"
READ=0
FORCE=0
while [ $# -gt 0 ]; do
  case "$1" in
    --actor-ids) [ $# -ge 2 ] || die "--actor-ids needs a value"; IDS="$2"; shift 2 ;;
    --read) READ=1; shift ;;
    --force) FORCE=1; shift ;;
    -h|--help) usage; exit 0 ;;
    -*) die "unknown flag $1 (try --help)" ;;
    *) [ -z "$DIR" ] || die "one DIR only"; DIR="$1"; shift ;;
  esac
done
[ -n "$DIR" ] || { usage >&2; exit 2; }
[[ "$IDS" =~ ^(\*|[0-9]+|[0-9]+-[0-9]+)$ ]] || die "--actor-ids: expected 7, 0-63 or *, got '$IDS'"

umask 077
mkdir -p "$DIR"
chmod 700 "$DIR"

token() {
  if command -v openssl >/dev/null 2>&1; then
    openssl rand -hex 32
  else
    head -c 32 /dev/urandom | od -An -tx1 | tr -d ' \n'
  fi
}

# the token in FILE, made when absent (or with --force)
ensure() {
  local f="$DIR/$1"
  if [ "$FORCE" = 1 ] || [ ! -s "$f" ]; then
    token >"$f.tmp"
    echo >>"$f.tmp"
    mv "$f.tmp" "$f"
  fi
}

# what a server holds for a token: sha256:<hex> of the token's bytes, no newline
digest() {
  local t
  t="$(tr -d ' \t\r\n' <"$DIR/$1")"
  printf 'sha256:%s\n' "$(printf '%s' "$t" | sha256sum | cut -d' ' -f1)"
}

ensure learner.token
ensure trainer.token
ensure actor.token
digest learner.token >"$DIR/learner.sha256"
digest trainer.token >"$DIR/trainer.sha256"
{
  echo "# actor ids  token digest (scripts/make-credentials.sh)"
  echo "$IDS $(digest actor.token)"
} >"$DIR/actor.tokens"
if [ "$READ" = 1 ]; then
  ensure read.token
fi
chmod 600 "$DIR"/*
echo "make-credentials: credentials in $DIR (actor.token may insert under actor ids $IDS)"
