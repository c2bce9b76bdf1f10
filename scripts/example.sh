#!/usr/bin/env bash
# The main job on the bundled example data (the real INI Zurich recordings in logs/ini/):
# identify the rig on the Test recordings, compare every model on the Validate ones,
# score the identified model against a black-box ARX, diagnose the sim-to-real gap, and
# render a video of the identified model against one.
# Results go to runs/example/ (override with OUT=DIR).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-runs/example}
S2R=${S2R:-.venv/bin/s2r-sysid}
mkdir -p "$OUT"
echo "== 1/6 the logs"
"$S2R" log info logs/ini/test/*.mcap logs/ini/validate/*.mcap --json "$OUT/log_info.json" > "$OUT/log_info.txt"
echo "70 recordings; per-file details in $OUT/log_info.txt"
echo "== 2/6 identify the rig (train: logs/ini/test, score: logs/ini/validate)"
"$S2R" fit logs/ini/test/*.mcap --heldout logs/ini/validate/*.mcap --out "$OUT/fit"
echo "== 3/6 compare gymnasium, gymnasium_rig, nominal and identified models"
"$S2R" compare logs/ini/validate/*.mcap --params "$OUT/fit/identified.json" \
    --json "$OUT/compare.json" --plots "$OUT/compare"
echo "== 4/6 against what the data alone can predict: a black-box ARX, and the identified model's ensemble mean"
"$S2R" compare logs/ini/validate/*.mcap --params "$OUT/fit/identified.json" \
    --model arx --model ensemble --train logs/ini/test/*.mcap --json "$OUT/compare_arx.json" > "$OUT/compare_arx.txt"
sed -n '/^RMSE x/,/^RMSE theta on/p' "$OUT/compare_arx.txt" | grep -Ev "gymnasium|nominal|on the circle"
echo "== 5/6 diagnose the gap"
"$S2R" diagnose logs/ini/test/*.mcap --heldout logs/ini/validate/*.mcap \
    --json "$OUT/diagnosis.json" --report "$OUT/diagnosis"
echo "== 6/6 see it: the identified model against a real recording (translucent: its open-loop prediction)"
"$S2R" render logs/ini/validate/Experiment-2550.mcap --params "$OUT/fit/identified.json" --overlay \
    --out "$OUT/overlay.mp4"
echo "next, with a rig (not run here: it trains and deploys, tens of minutes; docs/loop.md):"
echo "  $S2R loop --port /dev/ttyACM0 --out runs/loop      # or --rig lagged: the virtual rig behind a pty"
echo "done: $OUT/fit/identified.json, $OUT/compare.json, $OUT/compare_arx.json, $OUT/diagnosis/report.html, $OUT/overlay.mp4"
