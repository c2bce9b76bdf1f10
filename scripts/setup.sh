#!/usr/bin/env bash
# One-time set-up on a fresh machine: a virtual environment with s2r-sysid and its
# dependencies. torch (only for the optional `train` extra) is pinned to the CPU build
# through constraints.txt. Idempotent; re-run after changing pyproject.toml.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
PYTHON=${PYTHON:-python3}
# the system packages: OSMesa (render), avr-gcc, avr-libc, simavr, g++ (firmware); apt-get as
# root. They run alongside the Python set-up (neither needs the other), their output shown after.
SYS_LOG=$(mktemp "${TMPDIR:-/tmp}/s2r-system-packages.XXXXXX")
bash scripts/system-packages.sh > "$SYS_LOG" 2>&1 &
SYS_PID=$!
# on any exit (a failed pip too) the system packages are waited for: apt-get is never left running
trap 'wait "$SYS_PID" 2> /dev/null || true; rm -f "$SYS_LOG"' EXIT
if [ ! -x "$VENV/bin/python" ]; then
  "$PYTHON" -m venv "$VENV"
fi
# --no-compile: pip would byte-compile every module of every package (torch and ray alone are
# ~17 000 files, ~2 min of CPU here); Python compiles the few it imports when first imported.
"$VENV/bin/python" -m pip install -q --no-compile --upgrade pip
# the train extra (stable-baselines3, CPU torch pinned by constraints.txt): make test trains a tiny policy;
# the ray extra (Ray Tune): make test runs a tiny study sweep on a local Ray instance
"$VENV/bin/python" -m pip install -q --no-compile -c constraints.txt -e ".[test,train,ray]"
SYS_STATUS=0
wait "$SYS_PID" || SYS_STATUS=$?
cat "$SYS_LOG"
if [ "$SYS_STATUS" != 0 ]; then
  echo "error: scripts/system-packages.sh failed (exit $SYS_STATUS); its output is above" >&2
  exit "$SYS_STATUS"
fi
"$VENV/bin/python" -c "import s2r_sysid, mujoco, casadi, mcap, gymnasium; print('s2r-sysid set up in', '$VENV')"
