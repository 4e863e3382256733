#!/usr/bin/env sh
# The test suite: unit tests (tests/unit: no process, no network; ./test.sh tests/unit is the
# quick loop) and integration tests with real processes on loopback (tests/integration).
# It runs in parallel (pytest-xdist; tests/conftest.py names the tests that must run one after
# the other), two workers per core: most integration tests wait on real time (wall-time
# missions, MAVLink at 1x), so a core holds two. LBCS_TEST_WORKERS=N chooses, -n 0 runs in one process.
set -eu
root=$(cd "$(dirname "$0")" && pwd)
"$root/scripts/ensure-venv.sh"
cd "$root"
# A subset of the tests is the quick loop: Hypothesis fuzzing at a twentieth of its deep budget
# (tests/livebus.py fuzz_examples); the whole suite, as CI runs it, at a fifth; LBCS_FUZZ=deep: all.
if [ "$#" -gt 0 ] && [ -z "${LBCS_FUZZ:-}" ]; then export LBCS_FUZZ=quick; fi
workers=${LBCS_TEST_WORKERS:-$((2 * $(nproc 2>/dev/null || echo 1)))}
exec "$root/.venv/bin/python" -m pytest -q -n "$workers" --dist loadgroup "$@"
