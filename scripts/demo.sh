#!/usr/bin/env bash
# `make demo`: the main job end to end on the small recipe (goinav-mini-v2): condition sheets, generate,
# validate, encode, train (tiny preset), evaluate (a limited suite), score with plots, show the table.
# Everything lands under demo_out/ (git-ignored). Re-running reuses what is already there.
set -euo pipefail
cd "$(dirname "$0")/.."
GOINAV=.venv/bin/goinav
OUT=${DEMO_OUT:-demo_out}
DATA=$OUT/goinav-mini-v2
RUN=$OUT/runs/geomamba-tiny
RESULTS=$OUT/results
# The demo's weight-free encoder keeps it inside 15 minutes on 2 CPU cores; for DINOv2 features use
# ENCODER=dinov2 (about 0.1 s per frame here) and PRESET=cpu.
ENCODER=${ENCODER:-pixelpool-384}
PRESET=${PRESET:-tiny}
LIMIT=${LIMIT:-6}
SEEDS=${SEEDS:-42 43 44}
mkdir -p "$OUT"
start=$(date +%s)
step() { echo; echo "== $1  ($(( $(date +%s) - start )) s)"; }

step "1/7 condition sheets: one PNG per condition family"
$GOINAV sim show --all --layout 90 -o "$OUT/sheets"

step "2/7 generate the goinav-mini-v2 dataset (MCAP episodes, Parquet indexes, manifest, card)"
if [[ -f $DATA/dataset.json ]]; then
  $GOINAV generate --recipe datasets/goinav-mini-v2.toml --out "$DATA" --workers 2 --resume
else
  $GOINAV generate --recipe datasets/goinav-mini-v2.toml --out "$DATA" --workers 2
fi

step "3/7 validate it"
$GOINAV validate --dataset "$DATA"

step "4/7 encode every frame view once with the frozen encoder ($ENCODER)"
$GOINAV encode --dataset "$DATA" --encoder "$ENCODER"

step "5/7 train GeoMamba-WM ($PRESET preset: stage 0 geometry autoencoder, stage 1 aligned, stage 2 90/10)"
# A smoke test of the pipeline, seconds of training: its stage 0 is expected to warn that the decoder
# barely reads its latent (goinav train's "latent use" line); a real run uses --preset cpu or paper.
if [ "$PRESET" = tiny ]; then echo "(tiny: a smoke test of the whole pipeline, not a trained model; expect stage 0's latent-use warning)"; fi
rm -rf "$RUN"
$GOINAV train --dataset "$DATA" --preset "$PRESET" --features "$ENCODER" --out "$RUN"

step "6/7 closed-loop evaluation: GeoMamba-WM with CEM, the A* oracle and the random floor ($LIMIT jobs, seeds $SEEDS)"
rm -rf "$RESULTS"
# shellcheck disable=SC2086  # SEEDS is a list of numbers
$GOINAV eval --checkpoint "$RUN" --dataset "$DATA" --limit "$LIMIT" --seeds $SEEDS --planner-preset cpu --threads 1 --batch-envs 32 --out "$RESULTS/geomamba-tiny"
# shellcheck disable=SC2086
$GOINAV eval --policy oracle --dataset "$DATA" --limit "$LIMIT" --seeds $SEEDS --workers 2 --out "$RESULTS/oracle"
# shellcheck disable=SC2086
$GOINAV eval --policy random --dataset "$DATA" --limit "$LIMIT" --seeds $SEEDS --workers 2 --out "$RESULTS/random"

step "7/7 score (SR and SoftSPL with the A* geodesic oracle) and draw the paths"
$GOINAV score "$RESULTS" --partial --plots

echo
echo "demo finished in $(( $(date +%s) - start )) s"
echo "condition sheets:  $OUT/sheets/"
echo "dataset and card:  $DATA/ (README.md)"
echo "training run:      $RUN/ (metrics.jsonl, loss_curve.png, checkpoints/)"
echo "scores:            $RESULTS/scores.md, scores.csv, scores.json"
echo "path plots:        $RESULTS/plots/index.html"
