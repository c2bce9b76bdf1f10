#!/usr/bin/env bash
# The installed package, as a user gets it: build the wheel, install it (not editable) into a
# fresh virtual environment (-c constraints.txt; --no-compile: modules compile when first
# imported; pip's cache makes the dependencies quick to install after `make setup`) and run
# `fit`, `compare`, `render` and `bench sim --quick` from a folder outside the checkout, on a few of
# the bundled INI recordings (logs/ini/) copied there. Every MuJoCo command needs the model
# the wheel ships. Called by `make check-wheel` and by CI after `make test`. KEEP=1 keeps
# the work folder.
set -euo pipefail
cd "$(dirname "$0")/.."
REPO=$PWD
VENV=${VENV:-.venv}
PYTHON=${PYTHON:-$VENV/bin/python}
[ -x "$PYTHON" ] || PYTHON=python3
WORK=$(mktemp -d "${TMPDIR:-/tmp}/s2r-wheel.XXXXXX")
if [ "${KEEP:-0}" = 1 ]; then echo "work folder: $WORK"; else trap 'rm -rf "$WORK"' EXIT; fi
unset PYTHONPATH S2R_MODEL
passed=0

ok() { passed=$((passed + 1)); echo "ok: $* (${SECONDS} s)"; }
# Run a command with its stderr (pip's notices, fit's progress) kept in a file, shown on failure.
quiet() {
  local log=$WORK/stderr.txt
  if ! "$@" 2> "$log"; then cat "$log" >&2; echo "wheel: failed: $*" >&2; exit 1; fi
}

echo "== build the wheel"
# From a copy of the source files (tracked and new, not ignored): a stale build/ of the
# checkout can never leak into the wheel, and the checkout gets no build/ folder.
mkdir -p "$WORK/src"
if git -C "$REPO" rev-parse --is-inside-work-tree > /dev/null 2>&1; then
  git -C "$REPO" ls-files -z -co --exclude-standard | tar --null --ignore-failed-read -T - -cf - 2> /dev/null \
    | tar -xf - -C "$WORK/src"
else
  tar --exclude=./.venv --exclude=./build --exclude=./runs -cf - . | tar -xf - -C "$WORK/src"
fi
quiet "$PYTHON" -m pip wheel "$WORK/src" --no-deps -q -w "$WORK/dist"
WHEEL=$(ls "$WORK"/dist/s2r_sysid-*.whl)
"$PYTHON" - "$WHEEL" <<'EOF'
import sys, zipfile
names = set(zipfile.ZipFile(sys.argv[1]).namelist())
need = {"s2r_sysid/data/cartpole.xml", "s2r_sysid/__main__.py"} | {
    f"s2r_sysid/logio/schemas/cartpole.{t}.json" for t in ("command", "measurement", "episode", "raw")}
missing = sorted(need - names)
sys.exit(f"the wheel lacks {', '.join(missing)}" if missing else 0)
EOF
ok "$(basename "$WHEEL") carries the MJCF model and the log schemas"

echo "== install it into a fresh venv"
quiet "$PYTHON" -m venv "$WORK/venv"
quiet "$WORK/venv/bin/python" -m pip install -q --no-compile --disable-pip-version-check -c "$REPO/constraints.txt" "$WHEEL"
S2R="$WORK/venv/bin/s2r-sysid"
mkdir -p "$WORK/run/logs"
cp "$REPO"/logs/ini/test/Experiment-250[0-5].mcap "$REPO"/logs/ini/validate/Experiment-255[0-2].mcap "$WORK/run/logs/"
cd "$WORK/run"
"$WORK/venv/bin/python" - <<'EOF'
import pathlib, s2r_sysid
from s2r_sysid.sim.mujoco_model import default_model_path
where = pathlib.Path(s2r_sysid.__file__).resolve()
assert "site-packages" in where.parts, f"s2r_sysid imported from {where}, not the installed wheel"
assert default_model_path().is_file() and "site-packages" in default_model_path().parts, default_model_path()
EOF
ok "s2r_sysid imported from the installed wheel, its model found"

echo "== s2r-sysid fit (6 recordings, 3 held out)"
quiet "$S2R" fit logs/Experiment-250?.mcap --heldout logs/Experiment-255?.mcap --out fit > fit.txt
tail -n 3 fit.txt
"$WORK/venv/bin/python" - <<'EOF'
import json
d = json.load(open("fit/identified.json"))
assert d["format"] == "s2r-fit/1" and d["status"] == "converged", d["status"]
assert d["mujoco_check"], "no MuJoCo check in identified.json"
EOF
ok "fit converged, with its MuJoCo check"

echo "== s2r-sysid compare"
quiet "$S2R" compare logs/Experiment-255?.mcap --params fit/identified.json --json compare.json > compare.txt
tail -n 5 compare.txt
"$WORK/venv/bin/python" - <<'EOF'
import json
d = json.load(open("compare.json"))
assert d["format"] == "s2r-compare/1"
assert {"gymnasium", "gymnasium_rig", "nominal", "identified"} <= set(d["models"]), list(d["models"])
EOF
ok "compare scored gymnasium, gymnasium_rig, nominal (the shipped MJCF) and identified"

echo "== s2r-sysid render (offscreen, the identified model over a recording)"
quiet "$S2R" render logs/Experiment-2550.mcap --params fit/identified.json --overlay --size 160x120 --duration 1 \
    --out overlay.mp4 > render.txt
cat render.txt
[ -s overlay.mp4 ] || { echo "wheel: render wrote no overlay.mp4" >&2; exit 1; }
ok "render wrote an mp4 with the wheel's model and ffmpeg"

echo "== s2r-sysid bench sim --quick"
quiet "$S2R" bench sim --quick --json bench.json
"$WORK/venv/bin/python" -m s2r_sysid --help > /dev/null
ok "bench sim --quick ran; python -m s2r_sysid runs"

echo "wheel: $passed passed, 0 failed"
