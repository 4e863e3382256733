#!/usr/bin/env sh
# The test suite: unit tests of the math and integration tests with real processes on loopback.
set -eu
root=$(cd "$(dirname "$0")" && pwd)
"$root/scripts/ensure-venv.sh"
cd "$root"
exec "$root/.venv/bin/python" -m pytest -q "$@"
