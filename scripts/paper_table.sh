#!/usr/bin/env bash
# The paper's paired table on the twin from nothing, with no stand-in and no privileged evidence:
#
#   1. calibrate the estimator's error model on rendered frames (the evaluations' perception)
#   2. collect nominal (base) episodes with the expert's chunks -> train FRR (visual context) -> export
#   3. collect source trajectories under native FRR execution -> label (state-restore replays) -> fit H5
#   4. label held-out FRR episodes -> choose thresholds; label other ones -> local BR / HR / precision
#   5. paired evaluation on disjoint seeds: base, frequent, frr, frr_mod, the peers (VLA-Corrector and its OGG,
#      FutureRTC at d = 2 and 4, RTC; their models trained on the nominal episodes of stage 2), the
#      Table II ablations and cerevla (Tables I / II / III)
#   6. the same seeds with the privileged stand-in residual: a labelled ablation (report_standin/)
#
# Every stage's seeds are disjoint and printed. The last stdout line is the evaluation's JSON
# summary (the object `cerevla-eval --json` prints).
#
#   scripts/paper_table.sh [--quick] [--out DIR]        (make paper-table [QUICK=1] [OUT=DIR])
#
# Sizes: full about 1.5-2 h on 2 cores; --quick about 10 min.
set -euo pipefail
OUT=out/paper_table
QUICK=0
while [ $# -gt 0 ]; do
  case "$1" in
    --quick) QUICK=1 ;;
    --out) OUT="$2"; shift ;;
    --out=*) OUT="${1#--out=}" ;;
    *) echo "paper_table.sh: unknown argument $1 (use --quick, --out DIR)" >&2; exit 2 ;;
  esac
  shift
done
# Sizes (episodes per stage, optimizer steps); each can be overridden from the environment
# (N_EVAL=100 scripts/paper_table.sh ...), and the summary records what ran.
if [ "$QUICK" = 1 ]; then
  defaults=(N_EM=3 N_TRAIN=10 N_SRC=6 N_THR=3 N_LOCAL=3 N_EVAL=8 FRR_STEPS=300 PEER_STEPS=300 WORKERS=2)
else
  defaults=(N_EM=8 N_TRAIN=120 N_SRC=50 N_THR=20 N_LOCAL=20 N_EVAL=200 FRR_STEPS=2000 PEER_STEPS=1500 WORKERS=2)
fi
for kv in "${defaults[@]}"; do
  name=${kv%%=*}
  [ -n "${!name:-}" ] || declare "$kv"
done
S_EM=50000 S_TRAIN=10000 S_SRC=20000 S_THR=30000 S_LOCAL=40000 S_EVAL=0
export HF_HUB_OFFLINE=1
mkdir -p "$OUT"
log() { echo "[paper-table] $*" >&2; }
range() { echo "$1..$(( $1 + $2 - 1 ))"; }
log "seeds: error model $(range $S_EM $N_EM), FRR training $(range $S_TRAIN $N_TRAIN), source $(range $S_SRC $N_SRC)," \
    "thresholds $(range $S_THR $N_THR), local metrics $(range $S_LOCAL $N_LOCAL), evaluation $(range $S_EVAL $N_EVAL)"
log "sizes: error model $N_EM, FRR training $N_TRAIN, source $N_SRC, thresholds $N_THR, local $N_LOCAL," \
    "evaluation $N_EVAL episodes; FRR $FRR_STEPS steps, peers $PEER_STEPS steps; $WORKERS workers"
q() { "$@" --json > "$OUT/.last.json" || { log "failed: $*"; exit 1; }; }  # a stage's JSON summary

# 1. the estimator's error model, measured on rendered frames
[ -f "$OUT/error_model.json" ] || q cerevla-data calibrate-error-model --episodes "$N_EM" --seed "$S_EM" --out "$OUT/error_model.json"
PERCEPTION="error_model:$OUT/error_model.json"
log "perception: $PERCEPTION (a calibrated stand-in for the rendered estimator; see benchmarks/bench_error_model.py)"

collect() {  # NAME MODE SEED N [extra]
  local name=$1 mode=$2 seed=$3 n=$4; shift 4
  [ -f "$OUT/$name/meta/cerevla.json" ] && [ -f "$OUT/$name.parquet" ] && return
  rm -rf "$OUT/$name"
  q cerevla-data collect --mode "$mode" --episodes "$n" --seed "$seed" --perception "$PERCEPTION" --out "$OUT/$name" "$@"
  q cerevla-data convert "$OUT/$name" --out "$OUT/$name.parquet"
}
label() { [ -f "$OUT/$1_labels.parquet" ] || q cerevla-data label "$OUT/$1.parquet" --out "$OUT/$1_labels.parquet"; }

# 2. FRR from nominal episodes with the expert's chunks (the supervision), then its ONNX graph
collect train base "$S_TRAIN" "$N_TRAIN"
[ -f "$OUT/frr/model.safetensors" ] || q cerevla-models train-frr "$OUT/train.parquet" --out "$OUT/frr" --steps "$FRR_STEPS"
q cerevla-models export "$OUT/frr"
FRR="frr:$OUT/frr"
# the peers' learned pieces, on the same nominal episodes
[ -f "$OUT/dynamics/model.safetensors" ] || q cerevla-models train-dynamics "$OUT/train.parquet" --out "$OUT/dynamics" --steps "$PEER_STEPS"
[ -f "$OUT/handoff/model.safetensors" ] || q cerevla-models train-handoff "$OUT/train.parquet" --out "$OUT/handoff" --steps "$PEER_STEPS"

# 3. source trajectories under native FRR execution -> labels -> H5
collect source frr "$S_SRC" "$N_SRC" --residual "$FRR"
label source
q cerevla-models fit-h5 "$OUT/source_labels.parquet" --out "$OUT/h5"

# 4. thresholds on one held-out set, local metrics on another
collect thresholds frr "$S_THR" "$N_THR" --residual "$FRR"
label thresholds
q cerevla-models choose-thresholds "$OUT/thresholds_labels.parquet" --h5 "$OUT/h5/h5.json" --min_br 0.9 --out "$OUT/thresholds.json"
collect local frr "$S_LOCAL" "$N_LOCAL" --residual "$FRR"
label local

# 5. the paired evaluation, 6. the stand-in ablation on the same seeds
EVAL=(--episodes "$N_EVAL" --seed "$S_EVAL" --perception "$PERCEPTION" --h5 "$OUT/h5/h5.json"
      --thresholds "$OUT/thresholds.json" --workers "$WORKERS" --resume)  # a rerun continues an interrupted evaluation
q cerevla-eval --modes base,frr,cerevla --residual noisy_expert "${EVAL[@]}" --out "$OUT/report_standin"
MODES=base,frequent,frr,frr_mod,vla_corrector,vla_corrector_ogg,future_rtc@2,future_rtc@4,rtc@2,h1_only,h5_only,h1_h5,cerevla
cerevla-eval --modes "$MODES" --residual "$FRR" --labels "$OUT/local_labels.parquet" \
  --vla_corrector.dynamics "$OUT/dynamics" --future_rtc.handoff "$OUT/handoff" \
  "${EVAL[@]}" --out "$OUT/report" --json > "$OUT/summary.json"
log "report: $OUT/report/report.md (stand-in ablation: $OUT/report_standin/report.md)"
tail -n 1 "$OUT/summary.json"
