#!/usr/bin/env bash
# One-time set-up on a fresh machine: a virtual environment with s2r-sysid and its
# dependencies. torch (only for the optional `train` extra) is pinned to the CPU build
# through constraints.txt. Idempotent; re-run after changing pyproject.toml.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
PYTHON=${PYTHON:-python3}
# the system packages: OSMesa (render), avr-gcc, avr-libc, simavr, g++ (firmware); apt-get as root
bash scripts/system-packages.sh
if [ ! -x "$VENV/bin/python" ]; then
  "$PYTHON" -m venv "$VENV"
fi
"$VENV/bin/python" -m pip install -q --upgrade pip
# the train extra (stable-baselines3, CPU torch pinned by constraints.txt): make test trains a tiny policy;
# the ray extra (Ray Tune): make test runs a tiny study sweep on a local Ray instance
"$VENV/bin/python" -m pip install -q -c constraints.txt -e ".[test,train,ray]"
"$VENV/bin/python" -c "import s2r_sysid, mujoco, casadi, mcap, gymnasium; print('s2r-sysid set up in', '$VENV')"
