#!/usr/bin/env sh
# The test suite: unit tests (tests/unit: no process, no network; ./test.sh tests/unit is the
# one-minute loop) and integration tests with real processes on loopback (tests/integration).
# It runs on every core (pytest-xdist; tests/conftest.py names the tests that must run one
# after the other): LBCS_TEST_WORKERS=N chooses the number of workers, -n 0 runs in one process.
set -eu
root=$(cd "$(dirname "$0")" && pwd)
"$root/scripts/ensure-venv.sh"
cd "$root"
exec "$root/.venv/bin/python" -m pytest -q -n "${LBCS_TEST_WORKERS:-auto}" --dist loadgroup "$@"
