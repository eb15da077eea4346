#!/usr/bin/env bash
# The TLS secrets of the swarm stack (stack.yml): a CA, a server certificate signed by it for the
# names the services dial each other by, and three Docker secrets holding them.
#
# Usage: deploy/swarm/tls-secrets.sh [--dir DIR] [--prefix NAME] [--days N] [EXTRA_NAME...]
#   --dir     where the files go (default ./mscv-tls): ca.pem, ca.key, server.pem, server.key.
#             Keep ca.key somewhere safe (it signs the next certificate), not on the nodes.
#   --prefix  secret names NAME_ca, NAME_cert, NAME_key (default mscv_tls; the stack reads
#             another prefix from MSCV_TLS_SECRETS)
#   --days    the certificates' validity (default 365)
#   EXTRA_NAME  more DNS names or IP addresses for the server certificate, e.g. the main node's
#             name or address, for clients outside the swarm (`Client(addr, ca="ca.pem")`)
# The certificate is valid for learner, replay, model-trainer, policy-server, localhost and
# 127.0.0.1 (the health probes) and every EXTRA_NAME. A CA of your own works as well: create the
# three secrets from its files instead.
set -euo pipefail
dir=./mscv-tls
prefix=mscv_tls
days=365
extra=()
while [[ $# -gt 0 ]]; do
    case "$1" in
        --dir) dir="$2"; shift 2 ;;
        --prefix) prefix="$2"; shift 2 ;;
        --days) days="$2"; shift 2 ;;
        -h|--help) sed -n '2,16p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
        -*) echo "tls-secrets: unknown argument $1 (see --help)" >&2; exit 2 ;;
        *) extra+=("$1"); shift ;;
    esac
done
command -v openssl >/dev/null || { echo "tls-secrets: needs openssl" >&2; exit 1; }
command -v docker >/dev/null || { echo "tls-secrets: needs docker" >&2; exit 1; }
mkdir -p "$dir"
san="DNS:learner,DNS:replay,DNS:model-trainer,DNS:policy-server,DNS:localhost,IP:127.0.0.1"
for n in "${extra[@]}"; do
    if [[ "$n" =~ ^[0-9.]+$ || "$n" == *:* ]]; then san+=",IP:$n"; else san+=",DNS:$n"; fi
done
if [[ ! -s "$dir/ca.pem" || ! -s "$dir/ca.key" ]]; then
    openssl req -x509 -newkey rsa:2048 -nodes -days "$days" -subj "/CN=mscv swarm CA" \
        -keyout "$dir/ca.key" -out "$dir/ca.pem" \
        -addext "basicConstraints=critical,CA:TRUE" \
        -addext "keyUsage=critical,keyCertSign,cRLSign" 2>/dev/null
fi
openssl req -newkey rsa:2048 -nodes -subj "/CN=mscv" \
    -keyout "$dir/server.key" -out "$dir/server.csr" 2>/dev/null
ext="$(mktemp)"
trap 'rm -f "$ext" "$dir/server.csr" "$dir/ca.srl"' EXIT
printf 'subjectAltName=%s\nbasicConstraints=CA:FALSE\nkeyUsage=digitalSignature,keyEncipherment\nextendedKeyUsage=serverAuth\n' \
    "$san" >"$ext"
openssl x509 -req -in "$dir/server.csr" -CA "$dir/ca.pem" -CAkey "$dir/ca.key" -CAcreateserial \
    -days "$days" -extfile "$ext" -out "$dir/server.pem" 2>/dev/null
chmod 600 "$dir/ca.key" "$dir/server.key"
for pair in ca:ca.pem cert:server.pem key:server.key; do
    docker secret create "${prefix}_${pair%%:*}" "$dir/${pair#*:}" >/dev/null
done
echo "tls-secrets: secrets ${prefix}_ca, ${prefix}_cert, ${prefix}_key (server certificate for $san)"
