#!/usr/bin/env bash
# Set up .venv (torch, torchsph) and run a short 2D breaking dam with the VD+PS source term.
#   bash scripts/demo.sh [OUT_DIR]        (default runs/dam_break_2d)
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/_venv.sh
OUT=${1:-runs/dam_break_2d}
# at the package's defaults (every solve converges here)
"$VENV/bin/torchsph" run dam_break_2d --source VD+PS --t-end 0.4 --frame-dt 0.05 --out "$OUT" --overwrite
echo "output: $(cd "$OUT" && pwd) (stats.jsonl, summary.json, trajectory.npz, tensorboard/)"
