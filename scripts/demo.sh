#!/usr/bin/env bash
# `make demo`: the main job end to end on what exists today. Writes everything under demo_out/.
set -euo pipefail
cd "$(dirname "$0")/.."
GOINAV=.venv/bin/goinav
OUT=${DEMO_OUT:-demo_out}
mkdir -p "$OUT"
start=$(date +%s)

echo "== 1/1 condition sheets: one PNG per condition family =="
$GOINAV sim show --all --layout 90 -o "$OUT/sheets"

echo
echo "demo finished in $(( $(date +%s) - start )) s"
echo "condition sheets: $OUT/sheets/"
