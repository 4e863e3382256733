#!/usr/bin/env sh
# New random passwords for every role of the secure profile: rewrites the password in each
# <role>.json5 of DIR and writes a matching DIR/credentials.txt (the router's dictionary).
# Usage: deploy/secure/set-passwords.sh [DIR]   (default: this directory)
# Then copy <role>.json5 to the host that runs that role only, and credentials.txt to the router
# host only (mode 0600, owned by the user the router runs as).
set -eu
dir=${1:-$(dirname "$0")}
umask 077
tmp=$(mktemp "$dir/.credentials.XXXXXX")
trap 'rm -f "$tmp"' EXIT
for role in controller plant mission bridge recorder observer; do
  f="$dir/$role.json5"
  [ -f "$f" ] || { echo "set-passwords: $f not found" >&2; exit 1; }
  pw=$(openssl rand -hex 16)
  sed -i "s/\(user: \"$role\", password: \"\)[^\"]*\"/\1$pw\"/" "$f"
  grep -q "password: \"$pw\"" "$f" || { echo "set-passwords: no usrpwd line for $role in $f" >&2; exit 1; }
  printf '%s:%s\n' "$role" "$pw" >> "$tmp"
done
mv "$tmp" "$dir/credentials.txt"
trap - EXIT
echo "new passwords in $dir/*.json5 and $dir/credentials.txt"
