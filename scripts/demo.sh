#!/usr/bin/env bash
# The main job on the sample dataset shipped in datasets/: check the twin, label the sample by
# state-restore replays, fit H5 on the labels, run the governed loop on the twin (MCAP log),
# and a small paired evaluation (tables and plots).
# Outputs land in $OUT (default out/demo).
set -euo pipefail
OUT=${OUT:-out/demo}
SAMPLE=${SAMPLE:-datasets/so101_orange_basket_frr_sample}
mkdir -p "$OUT"
cerevla-data twin-check
cerevla-data info "$SAMPLE"
cerevla-data label "$SAMPLE" --out "$OUT/labels.parquet" --audit 10
cerevla-models fit-h5 "$OUT/labels.parquet" --out "$OUT/h5"
cerevla-deploy run --robot.type=sim --robot.seed=3 --mode=cerevla --residual.type=noisy_expert --h5="$OUT/h5/h5.json" \
    --realtime=false --log.dir="$OUT/runs"
cerevla-eval --modes base,frr,cerevla --residual noisy_expert --episodes 6 --seed 100 --h5 "$OUT/h5/h5.json" --workers 2 --out "$OUT/eval"
echo "demo outputs in $OUT: labels.parquet, h5/h5.json, runs/*.mcap + summaries, eval/ (episodes.parquet, report.md, plots)"
