#!/usr/bin/env bash
# The main job on the sample dataset shipped in datasets/: check the twin, label the sample by
# state-restore replays, fit H5 on the labels. Outputs land in $OUT (default out/demo).
set -euo pipefail
OUT=${OUT:-out/demo}
SAMPLE=${SAMPLE:-datasets/so101_orange_basket_frr_sample}
mkdir -p "$OUT"
cerevla-data twin-check
cerevla-data info "$SAMPLE"
cerevla-data label "$SAMPLE" --out "$OUT/labels.parquet" --audit 10
cerevla-models fit-h5 "$OUT/labels.parquet" --out "$OUT/h5"
echo "demo outputs in $OUT: labels.parquet, h5/h5.json"
