#!/usr/bin/env bash
# The main job on the sample dataset shipped in datasets/, with learned parts only (no stand-in
# residual, no privileged evidence: the view is the calibrated error model of the rendered estimator,
# named in every table), small enough for a few minutes on 2 cores:
#   1. check the twin; train FRR on the sample's recorded chunks (its expert chunks are the supervision)
#   2. calibrate the orange estimator's error model on 2 rendered episodes per mode, then collect source
#      and threshold episodes under frr_mod (the learned alpha the governor governs) with it as the
#      robot's view (the calibrated stand-in for the rendered estimator that scripts/paper_table.sh uses)
#   3. label them by state-restore replays, fit H5, choose each governed row's thresholds
#   4. the governed loop on the twin (MCAP log) and a paired evaluation: base, frr_mod, h5_only, cerevla
# Seeds: sample 0-5 (FRR), error model 50000-50001, source 1000-1009, thresholds 2000-2005, evaluation
# 100-111 (QUICK: fewer from each start): disjoint.
# Outputs land in $OUT (default out/demo). The full-size pipeline is scripts/paper_table.sh.
# QUICK=1 runs every step at about half the size (the test suite's end-to-end check of this script).
set -euo pipefail
OUT=${OUT:-out/demo}
SAMPLE=${SAMPLE:-datasets/so101_orange_basket_frr_sample}
if [ "${QUICK:-0}" = 1 ]; then N_EM=1 FRR_STEPS=200 N_SRC=6 N_THR=4 N_EVAL=6; else N_EM=2 FRR_STEPS=400 N_SRC=10 N_THR=6 N_EVAL=12; fi
mkdir -p "$OUT"
cerevla-data twin-check
cerevla-data info "$SAMPLE"
[ -f "$OUT/error_model.json" ] || cerevla-data calibrate-error-model --episodes "$N_EM" --seed 50000 --out "$OUT/error_model.json"
P="error_model:$OUT/error_model.json"
cerevla-data convert "$SAMPLE" --out "$OUT/sample.parquet"
[ -f "$OUT/frr/model.safetensors" ] || cerevla-models train-frr "$OUT/sample.parquet" --out "$OUT/frr" --steps "$FRR_STEPS"
for stage in "source 1000 $N_SRC" "thresholds 2000 $N_THR"; do
  set -- $stage
  [ -f "$OUT/$1/meta/cerevla.json" ] || cerevla-data collect --mode frr_mod --residual.type=frr --residual.path="$OUT/frr" --perception.source "$P" \
      --episodes "$3" --seed "$2" --out "$OUT/$1"
  [ -f "$OUT/$1_labels.parquet" ] || cerevla-data label "$OUT/$1" --out "$OUT/$1_labels.parquet" --audit 5
done
cerevla-models fit-h5 "$OUT/source_labels.parquet" --out "$OUT/h5" --folds 3
cerevla-models choose-thresholds "$OUT/thresholds_labels.parquet" --h5 "$OUT/h5/h5.json" --min_br 0.9 \
    --out "$OUT/thresholds.json"
cerevla-deploy run --robot.type=sim --seed=3 --perception.source="$P" --mode=cerevla --residual.type=frr \
    --residual.path="$OUT/frr" --h5="$OUT/h5/h5.json" --governor.thresholds="$OUT/thresholds.json" --realtime=false \
    --log.dir="$OUT/runs"
cerevla-eval --modes base,frr_mod,h5_only,cerevla --residual.type=frr --residual.path="$OUT/frr" --perception.source "$P" --episodes "$N_EVAL" --seed 100 \
    --h5 "$OUT/h5/h5.json" --governor.thresholds "$OUT/thresholds.json" --workers 2 --out "$OUT/eval"
echo "demo outputs in $OUT: error_model.json, frr/, *_labels.parquet, h5/h5.json, thresholds.json, runs/*.mcap +" \
     "summaries, eval/ (report.md, plots)"
