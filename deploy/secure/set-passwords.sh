#!/usr/bin/env sh
# Credentials for the secure profile, from the templates in this directory, into OUT (never into
# the repository): OUT/<role>.json5 (a fresh random password, absolute paths to OUT's
# certificates), OUT/router.json5 and OUT/credentials.txt (the router's dictionary). OUT is made
# mode 0700 and every file written 0600. Run make-certs.sh OUT first (or after: same OUT).
# Usage: deploy/secure/set-passwords.sh [OUT]   (default deploy/secure/out, ignored by git)
# Then give each host only what it needs: the router host router.json5, credentials.txt, ca.pem,
# router.pem, router-key.pem; a service host its <role>.json5, ca.pem, <role>.pem, <role>-key.pem.
# Per-vehicle pose ownership for your own vehicle list: python -m services.launch.secure_profile OUT --owner ...
set -eu
here=$(cd "$(dirname "$0")" && pwd)
out=${1:-$here/out}
umask 077
mkdir -p "$out"
chmod 0700 "$out"
out=$(cd "$out" && pwd)
[ "$out" != "$here" ] || { echo "set-passwords: OUT must not be the template directory $here" >&2; exit 1; }
case "$out" in *'|'*|*'&'*|*'\'*) echo "set-passwords: OUT path must not contain | & or \\" >&2; exit 1;; esac
tmp=$(mktemp "$out/.credentials.XXXXXX")
trap 'rm -f "$tmp" "$out"/.*.json5.tmp' EXIT
for role in controller plant mission bridge recorder observer operator; do
  f="$here/$role.json5"
  [ -f "$f" ] || { echo "set-passwords: template $f not found" >&2; exit 1; }
  pw=$(openssl rand -hex 16)
  sed -e "s|@SECURE_DIR@|$out|g" -e "s|@PASSWORD@|$pw|" "$f" > "$out/.$role.json5.tmp"
  grep -q "password: \"$pw\"" "$out/.$role.json5.tmp" || { echo "set-passwords: no @PASSWORD@ in $f" >&2; exit 1; }
  mv "$out/.$role.json5.tmp" "$out/$role.json5"
  printf '%s:%s\n' "$role" "$pw" >> "$tmp"
done
sed -e "s|@SECURE_DIR@|$out|g" "$here/router.json5" > "$out/.router.json5.tmp"
mv "$out/.router.json5.tmp" "$out/router.json5"
mv "$tmp" "$out/credentials.txt"
chmod 0600 "$out"/*.json5 "$out/credentials.txt"
trap - EXIT
echo "new passwords in $out/*.json5 and $out/credentials.txt (templates in $here unchanged)"
