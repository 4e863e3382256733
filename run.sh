#!/usr/bin/env sh
# The main job: the whole live system on the embedded default mission (sets itself up first).
# Any arguments go to `lbcs up` (e.g. ./run.sh scenarios/ex8_1_obstacle_free.toml --speedup 20).
set -eu
root=$(cd "$(dirname "$0")" && pwd)
"$root/scripts/ensure-venv.sh"
if [ "$#" -eq 0 ]; then set -- --speedup 5; fi
echo "[run] lbcs up $* (mission, plant and controller as processes; Ctrl-C stops them in order)" >&2
exec "$root/.venv/bin/lbcs" up "$@"
