#!/usr/bin/env bash
# A simulated season: two rows (seeds 0 and 1) of four weekly sessions (growth, ripening, harvest, new fruits),
# a manifest of them, and `fruittrack season` on it. Outputs go to out/season_demo (open report.html there).
# FRAMES (default 40) frames per session, ROW_M (default 2) metres per row; a second run resumes (skips every step).
set -euo pipefail
cd "$(dirname "$0")/.."
# FT: the fruittrack command (default: set up .venv here and use its fruittrack).
[ -n "${FT:-}" ] || { bash scripts/setup.sh; FT=.venv/bin/fruittrack; }
OUT=out/season_demo
FRAMES=${FRAMES:-40}
ROW_M=${ROW_M:-2}
mkdir -p "$OUT"
for seed in 0 1; do
  [ -f "$OUT/sim/row$seed/session_3/params.yaml" ] || $FT -q simulate "$OUT/sim/row$seed" --sessions 4 --seed "$seed" \
    --frames "$FRAMES" --regime easy --no-contact-sheet --overwrite --set simulation.row_length_m="$ROW_M" \
    --set simulation.mot_files=false
done
{
  echo "row,date,path"
  for seed in 0 1; do
    k=0
    for date in 2026-05-01 2026-05-08 2026-05-15 2026-05-22; do
      echo "row$seed,$date,sim/row$seed/session_$k"
      k=$((k + 1))
    done
  done
} > "$OUT/manifest.csv"
exec $FT season "$OUT/manifest.csv" --out "$OUT/season" "$@"
