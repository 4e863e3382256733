#!/usr/bin/env sh
# Test certificates for the TLS profile: a CA, a router and a client certificate (EC P-256).
# Usage: deploy/tls/make-certs.sh [OUT_DIR]   (default deploy/tls/out). Not for production keys.
set -eu
out=${1:-$(dirname "$0")/out}
mkdir -p "$out"
cd "$out"
openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -days 365 \
  -subj "/CN=lbcs-test-ca" -keyout ca-key.pem -out ca.pem 2>/dev/null
for name in router client; do
  openssl req -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -subj "/CN=$name" \
    -keyout "$name-key.pem" -out "$name.csr" 2>/dev/null
  printf 'subjectAltName=DNS:localhost,IP:127.0.0.1\nbasicConstraints=CA:FALSE\n' > "$name.ext"
  openssl x509 -req -in "$name.csr" -CA ca.pem -CAkey ca-key.pem -CAcreateserial -days 365 \
    -extfile "$name.ext" -out "$name.pem" 2>/dev/null
  rm -f "$name.csr" "$name.ext"
done
echo "certificates in $out"
