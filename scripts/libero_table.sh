#!/usr/bin/env bash
# The learned FRR and the governor on LIBERO tasks, from nothing, in .venv-libero (`make libero`):
#
#   1. FRR: base episodes with the expert's chunks -> train-frr; then FRR_ROUNDS rounds of dataset
#      aggregation: episodes under `frr` with the round before's FRR (the expert labels the states the
#      corrections reach: in OSC deltas a correction repeated every tick moves the hand where no base
#      episode went) -> `cerevla-data merge` with everything before -> train-frr
#   2. the governor's labels from `frr_mod` episodes of the last FRR (state-restore replays, geometric
#      H1) -> fit-h5; threshold anchors from more -> choose-thresholds (row cerevla); with N_TUNE > 0,
#      `cerevla-eval tune` keeps the candidate with the best paired Net against frr_mod on tune seeds
#      (the anchors' BR / HR do not rank candidates as episodes do)
#   3. the paired evaluation (MODES) on init states no training seed used, one table (report.md, JSON)
#
# LIBERO's seed i starts from init state i mod 50. Every training stage draws its seeds from
# init states 0-29 (at most 30 episodes each, seeds S..S+N-1 with S a multiple of 50); the
# evaluation runs init states 30-49 under EVAL_REPEATS fixture seeds (30, 80, 130, ...). Perception
# is the `truth` stand-in (the object and goal points: the only perception LIBERO runs with).
#
#   scripts/libero_table.sh --task libero_goal/open_the_middle_drawer_of_the_cabinet [--out DIR] [--quick]
#                           [--policy DIR | --act]
#   scripts/libero_table.sh --suite libero_goal [--out DIR] [--quick]       (also: --task A,B,...)
#
# A suite (every task the expert covers, `cerevla_data.sim.libero.suites.COVERED`) or a list of tasks runs
# the same stages with one FRR, one H5 and one set of thresholds shared by its tasks, as the paper trains one
# per suite: each stage collects (and labels) every task on the same seeds, in DIR/<task>/, and
# `cerevla-data merge` joins them; the evaluation runs per task (DIR/governor_rN/eval/<task>/) and
# `cerevla-eval suite` pools them into one Table I (DIR/governor_rN/eval/suite/). The closed-loop tune runs
# one task, so a suite keeps the anchors' thresholds (N_TUNE is not used). --quick on a suite: its first 2 tasks.
#
# The nominal is the scripted stand-in unless --policy DIR names a LeRobot policy folder (SmolVLA, pi0.5,
# ACT: `save_pretrained` layout; it reads the cameras it was trained on, which LIBERO renders for it) or
# --act trains one first: N_DEMOS expert episodes with both cameras at IMAGE pixels (init states 0..,
# seeds 6000..) -> `cerevla-models train-nominal` (ACT_STEPS steps) -> $OUT/act, the nominal of every
# stage after it.
#
# ROWS=h1_only,h5_only,h1_h5,cerevla adds Table II's ablation rows, each with its own thresholds and tune.
# MODES with vla_corrector* or future_rtc* trains the peers' models on the base episodes first
# (`train-dynamics`, `train-handoff`, PEER_STEPS steps), e.g. MODES=base,frequent,frr,frr_mod,vla_corrector,base@2,future_rtc@2,cerevla.
#
# One task, defaults: about 25 min on 2 cores (--quick: about 3 min). Finished stages are skipped on a
# rerun (more FRR_ROUNDS add rounds; the governor's stages are per FRR round, in governor_rN/), an
# interrupted evaluation resumes. The last stdout line is the evaluation's JSON summary.
set -euo pipefail
TASK="" SUITE="" OUT="" QUICK=0 POLICY="" ACT=0 NOMINAL=()
while [ $# -gt 0 ]; do
  case "$1" in
    --task) TASK="$2"; shift ;;
    --task=*) TASK="${1#--task=}" ;;
    --suite) SUITE="$2"; shift ;;
    --suite=*) SUITE="${1#--suite=}" ;;
    --out) OUT="$2"; shift ;;
    --out=*) OUT="${1#--out=}" ;;
    --quick) QUICK=1 ;;
    --policy) POLICY="$2"; shift ;;
    --policy=*) POLICY="${1#--policy=}" ;;
    --act) ACT=1 ;;
    *) echo "libero_table.sh: unknown argument $1 (use --task T, --suite S, --out DIR, --quick, --policy DIR, --act)" >&2; exit 2 ;;
  esac
  shift
done
[ -z "$TASK" ] || [ -z "$SUITE" ] || { echo "libero_table.sh: --task or --suite, not both" >&2; exit 2; }
[ -n "$TASK$SUITE" ] || { echo "libero_table.sh: --task libero_goal/<task> (or libero_10/<task>, or a comma list) or --suite S is required" >&2; exit 2; }
[ -z "$POLICY" ] || [ "$ACT" = 0 ] || { echo "libero_table.sh: --policy DIR or --act, not both" >&2; exit 2; }
[ -z "$POLICY" ] || [ -f "$POLICY/config.json" ] || { echo "libero_table.sh: --policy $POLICY: no config.json (not a LeRobot policy folder)" >&2; exit 2; }
if [ -n "$SUITE" ]; then
  case "$SUITE" in libero_goal|libero_10) ;; *) echo "libero_table.sh: --suite $SUITE: libero_goal or libero_10" >&2; exit 2 ;; esac
  TASK=$(python -c "import sys; from cerevla_data.sim.libero.suites import COVERED
print(','.join(t for t in COVERED if t.startswith(sys.argv[1] + '/')))" "$SUITE") || {
    echo "libero_table.sh: --suite needs the project's Python (activate .venv-libero)" >&2; exit 2; }
fi
IFS=, read -r -a TASKS <<< "$TASK"
[ "$QUICK" = 0 ] || [ -z "$SUITE" ] || TASKS=("${TASKS[@]:0:2}")
MULTI=0
[ "${#TASKS[@]}" = 1 ] || MULTI=1
[ "$MULTI" = 0 ] || [ "$ACT" = 0 ] || { echo "libero_table.sh: --act trains on one task's demos; give --task T" >&2; exit 2; }
slug() { echo "${1//\//__}"; }
OUT=${OUT:-out/libero_table/$(slug "${SUITE:-${TASKS[0]}}")}
if [ "$QUICK" = 1 ]; then
  defaults=(N_TRAIN=6 N_AGG=6 FRR_ROUNDS=1 N_SRC=4 N_THR=3 N_TUNE=2 N_EVAL=4 EVAL_REPEATS=1 FRR_STEPS=200 PER_EPISODE=10 WORKERS=2
            N_DEMOS=2 ACT_STEPS=20 IMAGE=32 PEER_STEPS=100)
else
  defaults=(N_TRAIN=30 N_AGG=30 FRR_ROUNDS=3 N_SRC=20 N_THR=10 N_TUNE=20 N_EVAL=20 EVAL_REPEATS=3 FRR_STEPS=1500 PER_EPISODE=30 WORKERS=2
            N_DEMOS=30 ACT_STEPS=3000 IMAGE=64 PEER_STEPS=1500)
fi
for kv in "${defaults[@]}"; do
  name=${kv%%=*}
  [ -n "${!name:-}" ] || declare "$kv"
done
MODES=${MODES:-base,frr,frr_mod,cerevla}
# The governed rows that get thresholds, a tune and an evaluation row (Table II: h1_only,h5_only,h1_h5,cerevla);
# other than the default, their files carry the suffix _rows beside the cerevla-only ones.
ROWS=${ROWS:-cerevla} X=""
[ "$ROWS" = cerevla ] || X=_rows
EVAL_MODES=$MODES
for r in ${ROWS//,/ }; do [[ ",$MODES," == *",$r,"* ]] || EVAL_MODES+=",$r"; done
for n in N_TRAIN N_AGG N_SRC N_THR N_TUNE N_DEMOS; do
  [ "${!n}" -le 30 ] || { echo "libero_table.sh: $n=${!n}: a training stage takes at most 30 episodes (init states 0-29)" >&2; exit 2; }
done
[ "$N_EVAL" -le 20 ] || { echo "libero_table.sh: N_EVAL=$N_EVAL: the evaluation has 20 init states (30-49) per repeat" >&2; exit 2; }
# Seeds: training stages at multiples of 50 (init states 0..N-1); aggregation round r at S_AGG + 50 (r - 1).
S_TRAIN=1000 S_AGG=4000 S_SRC=2000 S_THR=3000 S_TUNE=5000 S_DEMOS=6000
export HF_HUB_OFFLINE=1 MUJOCO_GL=${MUJOCO_GL:-egl}
mkdir -p "$OUT"
log() { echo "[libero-table] $*" >&2; }
q() { "$@" --json > "$OUT/.last.json" || { log "failed: $*"; exit 1; }; }
[ "$MULTI" = 0 ] || { N_TUNE=0; log "${#TASKS[@]} tasks, one FRR / H5 / thresholds: ${TASKS[*]}"; }
log "$TASK -> $OUT; seeds: FRR training $S_TRAIN.. ($N_TRAIN), aggregation rounds 1..$FRR_ROUNDS at $S_AGG + 50 (r - 1).. ($N_AGG)," \
    "source $S_SRC.. ($N_SRC), thresholds $S_THR.. ($N_THR), tune $S_TUNE.. ($N_TUNE), evaluation init states 30..$((29 + N_EVAL)) x $EVAL_REPEATS"

collect_one() {  # TASK DIR MODE SEED N [extra]: a collect folder and its frames table DIR.parquet
  local task=$1 dir=$2 mode=$3 seed=$4 n=$5; shift 5
  [ -f "$dir/meta/cerevla.json" ] && [ -f "$dir.parquet" ] && return
  rm -rf "$dir"
  local nominal=("${NOMINAL[@]}")
  [ "$mode" != expert ] || nominal=()  # the demos' policy is the expert
  q cerevla-data collect --task "$task" --mode "$mode" --episodes "$n" --seed "$seed" --out "$dir" --workers "$WORKERS" \
    "${nominal[@]}" "$@"
  q cerevla-data convert "$dir" --out "$dir.parquet"
}
collect() {  # NAME MODE SEED N [extra]: OUT/NAME.parquet (a suite: each task's in OUT/<task>/NAME, merged)
  local name=$1; shift
  if [ "$MULTI" = 0 ]; then collect_one "${TASKS[0]}" "$OUT/$name" "$@"; return; fi
  local t parts=()
  for t in "${TASKS[@]}"; do
    mkdir -p "$OUT/$(slug "$t")/$(dirname "$name")"
    collect_one "$t" "$OUT/$(slug "$t")/$name" "$@"
    parts+=("$OUT/$(slug "$t")/$name.parquet")
  done
  [ -f "$OUT/$name.parquet" ] || q cerevla-data merge "${parts[@]}" --out "$OUT/$name.parquet"
}
label() {  # NAME: OUT/NAME_labels.parquet from the episodes of `collect NAME` (a suite: per task, merged)
  if [ "$MULTI" = 0 ]; then
    [ -f "$OUT/${1}_labels.parquet" ] || q cerevla-data label "$OUT/$1" --task "${TASKS[0]}" --out "$OUT/${1}_labels.parquet" \
      --per_episode "$PER_EPISODE" --workers "$WORKERS"
    return
  fi
  local t parts=()
  for t in "${TASKS[@]}"; do
    local dir="$OUT/$(slug "$t")/$1"
    [ -f "${dir}_labels.parquet" ] || q cerevla-data label "$dir" --task "$t" --out "${dir}_labels.parquet" \
      --per_episode "$PER_EPISODE" --workers "$WORKERS"
    parts+=("${dir}_labels.parquet")
  done
  [ -f "$OUT/${1}_labels.parquet" ] || q cerevla-data merge "${parts[@]}" --out "$OUT/${1}_labels.parquet"
}
train() {  # FRAMES FRR_DIR
  [ -f "$OUT/$2/model.safetensors" ] || q cerevla-models train-frr "$OUT/$1.parquet" --out "$OUT/$2" --steps "$FRR_STEPS" \
    --visual_column env_state
  [ -f "$OUT/$2/frr.onnx" ] || q cerevla-models export "$OUT/$2"
}

# 0. the nominal: the scripted stand-in, a given policy folder, or ACT trained here on the expert's demos
if [ "$ACT" = 1 ]; then
  collect demos expert "$S_DEMOS" "$N_DEMOS" --cameras agentview,eye_in_hand --image_size "${IMAGE}x$IMAGE"
  [ -f "$OUT/act/model.safetensors" ] || q cerevla-models train-nominal "$OUT/demos" --out "$OUT/act" --steps "$ACT_STEPS" \
    --batch_size 8
  POLICY=$OUT/act
fi
[ -z "$POLICY" ] || { NOMINAL=(--policy.path "$POLICY"); log "nominal: LeRobot policy $POLICY"; }

# 1. FRR, then rounds of aggregation under the FRR itself
collect train base "$S_TRAIN" "$N_TRAIN"
train train frr_r0
PEERS=()  # the peers' learned pieces, on the same base episodes, where MODES has them
if [[ ",$MODES," == *,vla_corrector* ]]; then
  [ -f "$OUT/dynamics/model.safetensors" ] || q cerevla-models train-dynamics "$OUT/train.parquet" --out "$OUT/dynamics" --steps "$PEER_STEPS"
  PEERS+=(--vla_corrector.dynamics "$OUT/dynamics")
fi
if [[ ",$MODES," == *,future_rtc* ]]; then
  [ -f "$OUT/handoff/model.safetensors" ] || q cerevla-models train-handoff "$OUT/train.parquet" --out "$OUT/handoff" --steps "$PEER_STEPS"
  PEERS+=(--future_rtc.handoff "$OUT/handoff")
fi
tables=("$OUT/train.parquet")
for r in $(seq 1 "$FRR_ROUNDS"); do
  collect "agg_r$r" frr $((S_AGG + 50 * (r - 1))) "$N_AGG" --residual.type=frr --residual.path="$OUT/frr_r$((r - 1))"
  tables+=("$OUT/agg_r$r.parquet")
  [ -f "$OUT/frames_r$r.parquet" ] || q cerevla-data merge "${tables[@]}" --out "$OUT/frames_r$r.parquet"
  train "frames_r$r" "frr_r$r"
done
FRR=(--residual.type=frr --residual.path="$OUT/frr_r$FRR_ROUNDS")
log "FRR: $OUT/frr_r$FRR_ROUNDS (${#tables[@]} tables of episodes)"

# 2. the governor's labels, H5 and thresholds, from frr_mod episodes of that FRR (a folder per FRR round,
#    so a rerun with more rounds does not reuse labels of an earlier FRR)
G=governor_r$FRR_ROUNDS
collect "$G/src" frr_mod "$S_SRC" "$N_SRC" "${FRR[@]}"
label "$G/src"
[ -f "$OUT/$G/h5/h5.json" ] || q cerevla-models fit-h5 "$OUT/$G/src_labels.parquet" --out "$OUT/$G/h5"
collect "$G/thr" frr_mod "$S_THR" "$N_THR" "${FRR[@]}"
label "$G/thr"
[ -f "$OUT/$G/thresholds$X.json" ] || q cerevla-models choose-thresholds "$OUT/$G/thr_labels.parquet" --h5 "$OUT/$G/h5/h5.json" \
  --min_br 0.9 --rows "$ROWS" --out "$OUT/$G/thresholds$X.json"
THR=$OUT/$G/thresholds$X.json EVAL=$G/eval_anchors$X
if [ "$N_TUNE" -gt 0 ]; then
  [ -f "$OUT/$G/tune$X/thresholds.json" ] || q cerevla-eval tune --task "${TASKS[0]}" --modes "$ROWS" "${FRR[@]}" "${NOMINAL[@]}" \
    --h5 "$OUT/$G/h5/h5.json" --governor.thresholds "$THR" --seed "$S_TUNE" --episodes "$N_TUNE" --workers "$WORKERS" --resume \
    --out "$OUT/$G/tune$X"
  THR=$OUT/$G/tune$X/thresholds.json EVAL=$G/eval$X
fi

# 3. the paired evaluation on init states 30-49, under EVAL_REPEATS fixture seeds, as one paired table
SEEDS=$(for i in $(seq 0 $((EVAL_REPEATS - 1))); do echo -n "$((30 + 50 * i))-$((29 + N_EVAL + 50 * i)),"; done)
log "evaluation: seeds ${SEEDS%,} (init states 30..$((29 + N_EVAL)))"
evaluate() {  # TASK DIR: one task's paired evaluation
  [ -f "$2/summary.json" ] && return
  q cerevla-eval --task "$1" --modes "$EVAL_MODES" "${FRR[@]}" "${NOMINAL[@]}" "${PEERS[@]}" --h5 "$OUT/$G/h5/h5.json" \
    --governor.thresholds "$THR" --seeds "${SEEDS%,}" --workers "$WORKERS" --resume --out "$2"
  cp "$OUT/.last.json" "$2/summary.json"
}
if [ "$MULTI" = 0 ]; then
  evaluate "${TASKS[0]}" "$OUT/$EVAL"
  cat "$OUT/$EVAL/summary.json"
  exit 0
fi
runs=()
for t in "${TASKS[@]}"; do
  evaluate "$t" "$OUT/$EVAL/$(slug "$t")"
  runs+=("$OUT/$EVAL/$(slug "$t")")
done
q cerevla-eval suite "${runs[@]}" --out "$OUT/$EVAL/suite"
log "suite report: $OUT/$EVAL/suite/report.md"
cat "$OUT/.last.json"
