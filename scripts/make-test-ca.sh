#!/usr/bin/env bash
# A throwaway certificate authority, one server and one client certificate signed by it, for
# tests and trials of TLS between hosts (never for production: the CA's key sits beside its
# certificate).
#
#   scripts/make-test-ca.sh DIR [NAME...]
#
# writes DIR/ca.pem, DIR/ca.key, DIR/server.pem, DIR/server.key, DIR/client.pem,
# DIR/client.key; the server certificate is valid for localhost, 127.0.0.1 and every NAME (DNS
# names or IP addresses), for 30 days. Then:
#   servers: MSCV_TLS_CERT=DIR/server.pem MSCV_TLS_KEY=DIR/server.key
#   clients: MSCV_TLS_CA=DIR/ca.pem
# and for mutual TLS, in addition:
#   servers: MSCV_TLS_CLIENT_CA=DIR/ca.pem
#   clients: MSCV_TLS_CLIENT_CERT=DIR/client.pem MSCV_TLS_CLIENT_KEY=DIR/client.key
set -euo pipefail
dir="${1:?usage: make-test-ca.sh DIR [NAME...]}"
shift
command -v openssl >/dev/null || { echo "make-test-ca: needs openssl" >&2; exit 1; }
mkdir -p "$dir"
san="DNS:localhost,IP:127.0.0.1"
for n in "$@"; do
    if [[ "$n" =~ ^[0-9.]+$ || "$n" == *:* ]]; then san+=",IP:$n"; else san+=",DNS:$n"; fi
done
openssl req -x509 -newkey rsa:2048 -nodes -days 30 -subj "/CN=mscv test CA" \
    -keyout "$dir/ca.key" -out "$dir/ca.pem" \
    -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" 2>/dev/null
openssl req -newkey rsa:2048 -nodes -subj "/CN=mscv server" \
    -keyout "$dir/server.key" -out "$dir/server.csr" 2>/dev/null
ext="$(mktemp)"
trap 'rm -f "$ext" "$dir/server.csr" "$dir/client.csr" "$dir/ca.srl"' EXIT
printf 'subjectAltName=%s\nbasicConstraints=CA:FALSE\nkeyUsage=digitalSignature,keyEncipherment\nextendedKeyUsage=serverAuth\n' "$san" > "$ext"
openssl x509 -req -in "$dir/server.csr" -CA "$dir/ca.pem" -CAkey "$dir/ca.key" -CAcreateserial \
    -days 30 -extfile "$ext" -out "$dir/server.pem" 2>/dev/null
openssl req -newkey rsa:2048 -nodes -subj "/CN=mscv client" \
    -keyout "$dir/client.key" -out "$dir/client.csr" 2>/dev/null
printf 'basicConstraints=CA:FALSE\nkeyUsage=digitalSignature,keyEncipherment\nextendedKeyUsage=clientAuth\n' > "$ext"
openssl x509 -req -in "$dir/client.csr" -CA "$dir/ca.pem" -CAkey "$dir/ca.key" -CAcreateserial \
    -days 30 -extfile "$ext" -out "$dir/client.pem" 2>/dev/null
chmod 600 "$dir/ca.key" "$dir/server.key" "$dir/client.key"
echo "make-test-ca: $dir/ca.pem, $dir/server.pem (for $san), $dir/client.pem"
