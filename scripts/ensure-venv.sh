#!/usr/bin/env sh
# Create .venv and install lbcs-swarm (with test extras) into it, once per pyproject.toml change.
# Says what it is doing on stderr: the first install takes a few minutes (numpy, numba, Zenoh,
# matplotlib ... are downloaded), so it shows the step pip is at; pip's own log is kept in
# .venv/pip-install.log and its last lines are shown if it fails.
set -eu
root=$(cd "$(dirname "$0")/.." && pwd)
venv="$root/.venv"
stamp="$venv/.installed"
log="$venv/pip-install.log"
start=$(date +%s)

say() {
  printf '[setup %3ds] %s\n' "$(( $(date +%s) - start ))" "$*" >&2
}

# Run pip in the background and report the package it is collecting or installing whenever that
# changes, so a long first install is never silent; returns pip's exit status.
pip_step() {
  what=$1
  shift
  say "$what"
  first=$(( $(wc -l <"$log") + 1 ))
  "$venv/bin/python" -m pip "$@" --progress-bar off >>"$log" 2>&1 &
  pid=$!
  shown=""
  while kill -0 "$pid" 2>/dev/null; do
    sleep 2
    now=$(tail -n +"$first" "$log" | grep -E '^(Collecting|Downloading|Using cached|Building|Installing collected|Successfully)' \
          | tail -n 1 | cut -c1-100)
    if [ -n "$now" ] && [ "$now" != "$shown" ]; then
      say "  $now"
      shown=$now
    fi
  done
  status=0
  wait "$pid" || status=$?
  if [ "$status" -ne 0 ]; then
    say "pip failed (exit $status); the end of $log:"
    tail -n 20 "$log" >&2
  fi
  return "$status"
}

if ! command -v python3 >/dev/null 2>&1; then
  echo "error: python3 not found: install Python 3.11 or newer" >&2
  exit 2
fi
if [ ! -x "$venv/bin/python" ]; then
  if ! python3 -c 'import sys; sys.exit(sys.version_info < (3, 11))'; then
    echo "error: $(python3 --version 2>&1) found; lbcs-swarm needs Python 3.11 or newer" >&2
    exit 2
  fi
  say "first run: creating $venv"
  python3 -m venv "$venv"
fi
if [ ! -f "$stamp" ] || [ "$root/pyproject.toml" -nt "$stamp" ]; then
  : >"$log"
  say "installing lbcs-swarm and its dependencies into $venv (about 3 minutes the first time; pip's log: $log)"
  pip_step "upgrading pip" install --upgrade pip
  pip_step "installing the project (numpy, numba, eclipse-zenoh, mcap, matplotlib, pytest ...)" \
    install -e "$root[test]"
  touch "$stamp"
  say "done: $venv is ready"
fi
