#!/usr/bin/env bash
# The main job on the bundled example data (the real INI Zurich recordings in logs/ini/):
# identify the rig on the Test recordings, compare every model on the Validate ones, and
# diagnose the sim-to-real gap. Results go to runs/example/ (override with OUT=DIR).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-runs/example}
S2R=${S2R:-.venv/bin/s2r-sysid}
mkdir -p "$OUT"
echo "== 1/4 the logs"
"$S2R" log info logs/ini/test/*.mcap logs/ini/validate/*.mcap --json "$OUT/log_info.json" > "$OUT/log_info.txt"
echo "70 recordings; per-file details in $OUT/log_info.txt"
echo "== 2/4 identify the rig (train: logs/ini/test, score: logs/ini/validate)"
"$S2R" fit logs/ini/test/*.mcap --heldout logs/ini/validate/*.mcap --out "$OUT/fit"
echo "== 3/4 compare gymnasium, gymnasium_rig, nominal and identified models"
"$S2R" compare logs/ini/validate/*.mcap --params "$OUT/fit/identified.json" \
    --json "$OUT/compare.json" --plots "$OUT/compare"
echo "== 4/4 diagnose the gap"
"$S2R" diagnose logs/ini/test/*.mcap --heldout logs/ini/validate/*.mcap \
    --json "$OUT/diagnosis.json" --report "$OUT/diagnosis"
echo "done: $OUT/fit/identified.json, $OUT/compare.json, $OUT/diagnosis/report.html"
