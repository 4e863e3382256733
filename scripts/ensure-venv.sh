#!/usr/bin/env sh
# Create .venv and install lbcs-swarm (with test extras) into it, once per pyproject.toml change.
# Says what it is doing on stderr: the first install takes a few minutes (numpy, numba, Zenoh,
# matplotlib ... are downloaded), so it shows the step pip is at; pip's own log is kept in
# .venv/pip-install.log and its last lines are shown if it fails.
#
# Ctrl-C (or SIGTERM) stops pip too (a background pip would otherwise ignore Ctrl-C and go on
# alone). The venv counts as ready only once everything installed and imports (.venv/.installed);
# a setup that was stopped or failed half-way leaves .venv/.installing, and the next run builds
# the venv afresh instead of reusing it. Two setups of one checkout at once (./test.sh beside
# ./run.sh) take turns: the second waits for the first (.venv.lock holds its pid).
set -eu
root=$(cd "$(dirname "$0")/.." && pwd)
venv="$root/.venv"
stamp="$venv/.installed"
marker="$venv/.installing"
log="$venv/pip-install.log"
lock="$root/.venv.lock"
start=$(date +%s)
pid=""
compile_pid=""
locked=""

say() {
  printf '[setup %3ds] %s\n' "$(( $(date +%s) - start ))" "$*" >&2
}

release() {
  if [ -n "$locked" ]; then rm -rf "$lock"; locked=""; fi
}

# Stop pip (and what it started) and say what is left behind.
on_signal() {
  trap - INT TERM HUP
  for p in $pid $compile_pid; do
    pkill -TERM -P "$p" 2>/dev/null || true
    kill -TERM "$p" 2>/dev/null || true
    wait "$p" 2>/dev/null || true
  done
  pid=""
  compile_pid=""
  say "interrupted: pip stopped; $venv is not ready (the next run builds it afresh)"
  release
  exit 130
}
trap on_signal INT TERM HUP
trap release EXIT

# One setup at a time per checkout: wait for a live one, take over from a dead one.
take_lock() {
  waited=0
  while ! mkdir "$lock" 2>/dev/null; do
    other=$(cat "$lock/pid" 2>/dev/null || true)
    if [ -n "$other" ] && kill -0 "$other" 2>/dev/null; then
      if [ "$waited" -eq 0 ]; then say "another setup of $venv is running (pid $other): waiting for it"; fi
      waited=1
      sleep 1
    elif [ -z "$other" ] && [ "$waited" -lt 3 ]; then
      waited=$((waited + 1))  # just made, its pid not written yet
      sleep 1
    else
      rm -rf "$lock"  # its setup died
    fi
  done
  echo $$ >"$lock/pid"
  locked=1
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
    sleep 1
    now=$(tail -n +"$first" "$log" | grep -E '^(Collecting|Downloading|Using cached|Building|Installing collected|Successfully)' \
          | tail -n 1 | cut -c1-100)
    if [ -n "$now" ] && [ "$now" != "$shown" ]; then
      say "  $now"
      shown=$now
    fi
  done
  status=0
  wait "$pid" || status=$?
  pid=""
  if [ "$status" -ne 0 ]; then
    say "pip failed (exit $status); the end of $log:"
    tail -n 20 "$log" >&2
  fi
  return "$status"
}

needs_install() {
  [ ! -f "$stamp" ] || [ -e "$marker" ] || [ "$root/pyproject.toml" -nt "$stamp" ]
}

if ! command -v python3 >/dev/null 2>&1; then
  echo "error: python3 not found: install Python 3.11 or newer" >&2
  exit 2
fi
if ! needs_install && [ -x "$venv/bin/python" ]; then
  exit 0  # ready: the common case, no lock needed
fi
take_lock
if needs_install || [ ! -x "$venv/bin/python" ]; then
  if [ -e "$marker" ] || { [ -d "$venv" ] && ! "$venv/bin/python" -c 'import pip' >/dev/null 2>&1; }; then
    say "a previous setup of $venv did not finish: building it afresh"
    rm -rf "$venv"
  fi
  if [ ! -x "$venv/bin/python" ]; then
    if ! python3 -c 'import sys; sys.exit(sys.version_info < (3, 11))'; then
      echo "error: $(python3 --version 2>&1) found; lbcs-swarm needs Python 3.11 or newer" >&2
      exit 2
    fi
    say "first run: creating $venv"
    mkdir -p "$venv"
    : >"$marker"
    python3 -m venv "$venv"
  fi
  : >"$marker"
  rm -f "$stamp"
  : >"$log"
  say "installing lbcs-swarm and its dependencies into $venv (about 3 minutes the first time; pip's log: $log)"
  pip_step "upgrading pip" install --upgrade pip
  # --no-compile: the bytecode is written below, on every core and beside the kernels' compile
  # (pip writes it one file at a time; figures in benchmarks/RESULTS.md, "The test suite").
  pip_step "installing the project (numpy, numba, eclipse-zenoh, mcap, matplotlib, pytest ...)" \
    install --no-compile -e "$root[test]"
  if ! "$venv/bin/python" -c 'import numpy, numba, zenoh, mcap, matplotlib, services.cli' >>"$log" 2>&1; then
    say "installed, but the project does not import; the end of $log:"
    tail -n 20 "$log" >&2
    exit 1
  fi
  touch "$stamp"
  rm -f "$marker"
  # Bytecode of the dependencies and of our own modules, written once: where
  # PYTHONDONTWRITEBYTECODE is set (as on these machines) every process would otherwise compile
  # what it imports again at each start (numpy, numba, Zenoh: seconds of CPU). In the background,
  # on every core, while the kernels compile on one.
  say "compiling the bytecode and the control kernels once (about a minute the first time)"
  site=$("$venv/bin/python" -c 'import sysconfig; print(sysconfig.get_path("purelib"))')
  "$venv/bin/python" -m compileall -q -j 0 "$site" "$root/services" "$root/interfaces" \
    "$root/lbcs_control" "$root/sim_plant" >"$venv/compileall.log" 2>&1 &
  compile_pid=$!
  # numba compiles on first use and caches in __pycache__: once here, not in every process that
  # starts first (a test suite's workers, the first run's services) at the same time.
  if ! "$venv/bin/python" -m sim_plant.warm "$root/scenarios/short_mission.toml" >>"$log" 2>&1; then
    say "warning: compiling ahead failed (each program compiles what it needs on first use); see $log"
  fi
  # compileall exits 1 when a file does not compile: some packages ship sources for other Python
  # versions (test data, templates); what imports is compiled all the same.
  wait "$compile_pid" || say "note: some files did not compile to bytecode (see $venv/compileall.log)"
  compile_pid=""
  say "done: $venv is ready"
fi
