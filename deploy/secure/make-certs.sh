#!/usr/bin/env sh
# Certificates for the secure profile: a CA, the router's certificate and one client certificate
# per role (CN = role name: controller, plant, mission, bridge, recorder, observer, operator),
# EC P-256. OUT_DIR is made mode 0700.
#
# Usage: deploy/secure/make-certs.sh [OUT_DIR] [ROUTER_SAN...]   (then set-passwords.sh OUT_DIR)
#   OUT_DIR      default deploy/secure/out (the path the shipped configs use)
#   ROUTER_SAN   extra subjectAltName entries for the router certificate, e.g. IP:10.0.0.1 or
#                DNS:hub.lan (localhost and 127.0.0.1 are always in); clients verify the router's
#                name against the address they connect to, so list every address they use.
# Test and demo use only: keys are unencrypted and valid for 365 days. The CA key stays in OUT_DIR;
# move it somewhere safe (or delete it) after issuing the certificates.
set -eu
out=${1:-$(dirname "$0")/out}
[ $# -gt 0 ] && shift
san="DNS:localhost,IP:127.0.0.1"
for extra in "$@"; do san="$san,$extra"; done
umask 077
mkdir -p "$out"
chmod 0700 "$out"
cd "$out"
umask 077
if [ ! -f ca.pem ] || [ ! -f ca-key.pem ]; then
  openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -days 365 \
    -subj "/CN=lbcs-secure-ca" -keyout ca-key.pem -out ca.pem 2>/dev/null
fi
issue() {  # issue NAME SAN EXTENDED_KEY_USAGE
  openssl req -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -subj "/CN=$1" \
    -keyout "$1-key.pem" -out "$1.csr" 2>/dev/null
  printf 'subjectAltName=%s\nbasicConstraints=CA:FALSE\nextendedKeyUsage=%s\n' "$2" "$3" > "$1.ext"
  openssl x509 -req -in "$1.csr" -CA ca.pem -CAkey ca-key.pem -CAcreateserial -days 365 \
    -extfile "$1.ext" -out "$1.pem" 2>/dev/null
  rm -f "$1.csr" "$1.ext"
}
issue router "$san" serverAuth,clientAuth
for role in controller plant mission bridge recorder observer operator; do
  issue "$role" "DNS:$role" clientAuth
done
chmod 0644 ./*.pem
chmod 0600 ./*-key.pem
echo "certificates in $out (router SAN: $san)"
