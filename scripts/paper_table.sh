#!/usr/bin/env bash
# The paper's paired table on the twin from nothing, with no stand-in and no privileged evidence:
#
#   1. calibrate the estimator's error model on rendered frames (the evaluations' perception)
#   2. collect nominal (base) episodes with the expert's chunks -> train FRR (visual context) -> export;
#      the peers' learned pieces (VLA-Corrector's f, FutureRTC's handoff) on the same episodes
#   3. the learned H1: collect under frr_mod -> train the RSSM (train-rssm) -> export
#   4. the label loop, round 0: source and threshold episodes collected under frr_mod (the learned alpha
#      the governor governs) -> labels (state-restore replays, H1 = the RSSM) -> fit H5 -> per-row
#      thresholds on the anchors
#   5. rounds 1..ROUNDS: the same, collected under cerevla governed by the round before's H5 and thresholds;
#      the last round's (every round's with TUNE_EVERY_ROUND=1) thresholds then go through `cerevla-eval tune`:
#      each governed row's candidate chosen in closed loop against frr_mod on tune seeds
#   6. the H1-geometric row (Table II): the last round's episodes labelled with the geometric H1 -> its own
#      H5 contract, thresholds and closed-loop choice
#   7. local BR / HR / precision anchors under cerevla governed by the last round
#   8. the paired evaluation on disjoint seeds (Tables I / II / III; the governor against frr_mod with
#      McNemar p and a bootstrap interval), the H1-geometric row beside it (report_h1_geometric/, paired
#      in the summary with the main run's frr_mod), and
#      each earlier round's cerevla on the same seeds (report_r0/ ...: what a round changed)
#   9. STANDIN=1: the same seeds with the privileged stand-in residual, a labelled ablation (report_standin/);
#      ANCHORS=1: cerevla at the last round's anchors' own thresholds, before the closed-loop choice
#      (report_anchors/: what the tune stage changed); GEOMETRIC=0 leaves out stage 6 and its row
#  10. RENDERED=1: the core rows (RENDERED_MODES) again on the same seeds with the rendered estimator itself
#      in the loop in place of its error model (report_rendered/; per-mode agreement under "rendered")
#
# Every stage's seeds are disjoint, printed, and recorded in its artifacts (a stage handed overlapping
# seeds refuses). The last stdout line is the evaluation's JSON summary (`cerevla-eval --json`), with
# the H1-geometric row under "h1_geometric".
#
#   scripts/paper_table.sh [--quick] [--out DIR]        (make paper-table [QUICK=1] [OUT=DIR])
#   scripts/paper_table.sh --suite libero_goal [--quick] [--out DIR]   (LIBERO, in .venv-libero: scripts/libero_table.sh)
#
# Sizes: full about 2 h on 2 cores (most of it the 200-seed evaluation); --quick about 15 min.
set -euo pipefail
for a in "$@"; do  # a LIBERO suite: the same stages, one FRR / H5 / thresholds over its tasks
  case "$a" in --suite|--suite=*) exec bash "$(dirname "$0")/libero_table.sh" "$@" ;; esac
done
OUT=out/paper_table
QUICK=0
while [ $# -gt 0 ]; do
  case "$1" in
    --quick) QUICK=1 ;;
    --out) OUT="$2"; shift ;;
    --out=*) OUT="${1#--out=}" ;;
    *) echo "paper_table.sh: unknown argument $1 (use --quick, --out DIR, --suite S)" >&2; exit 2 ;;
  esac
  shift
done
# Sizes (episodes per stage, optimizer steps, label rounds); each can be overridden from the environment
# (N_EVAL=100 scripts/paper_table.sh ...), and the summary records what ran.
if [ "$QUICK" = 1 ]; then
  defaults=(N_EM=3 N_TRAIN=10 N_RSSM=3 N_SRC=6 N_THR=4 N_TUNE=3 N_LOCAL=3 N_EVAL=8 FRR_STEPS=300 RSSM_STEPS=150
            PEER_STEPS=300 ROUNDS=0 TUNE_EVERY_ROUND=0 FOLDS=0 WORKERS=2 STANDIN=0 ANCHORS=0 GEOMETRIC=1 RENDERED=0)
else
  defaults=(N_EM=8 N_TRAIN=120 N_RSSM=40 N_SRC=50 N_THR=20 N_TUNE=40 N_LOCAL=20 N_EVAL=200 FRR_STEPS=2000
            RSSM_STEPS=1500 PEER_STEPS=1500 ROUNDS=1 TUNE_EVERY_ROUND=0 FOLDS=5 WORKERS=2 STANDIN=0 ANCHORS=0
            GEOMETRIC=1 RENDERED=0)
fi
for kv in "${defaults[@]}"; do
  name=${kv%%=*}
  [ -n "${!name:-}" ] || declare "$kv"
done
# Where the episodes run (collect, calibrate-error-model and cerevla-eval --executor): local (a process pool of
# WORKERS) or ray (ADDRESS: a cluster; empty: a local Ray with WORKERS CPUs). Every output is the same either way.
EXECUTOR=${EXECUTOR:-local} ADDRESS=${ADDRESS:-}
RUN_ON=(--workers "$WORKERS" --executor "$EXECUTOR" ${ADDRESS:+--address "$ADDRESS"})
MODES=${MODES:-base,frequent,frr,frr_mod,vla_corrector,vla_corrector_ogg,base_r10,vla_corrector_r10,base@2,future_rtc@2,base@4,future_rtc@4,rtc@2,rtc_handoff@2,h1_only,h5_only,h1_h5,cerevla}
# Round r's source / threshold / tune seeds start 1000 r above round 0's.
S_EM=50000 S_TRAIN=10000 S_RSSM=60000 S_SRC=20000 S_THR=30000 S_TUNE=70000 S_LOCAL=40000 S_EVAL=0
export HF_HUB_OFFLINE=1
mkdir -p "$OUT"
log() { echo "[paper-table] $*" >&2; }
range() { echo "$1..$(( $1 + $2 - 1 ))"; }
log "seeds: error model $(range $S_EM $N_EM), FRR training $(range $S_TRAIN $N_TRAIN), RSSM $(range $S_RSSM $N_RSSM)," \
    "source $(range $S_SRC $N_SRC), thresholds $(range $S_THR $N_THR), tune $(range $S_TUNE $N_TUNE) (round r: +1000 r)," \
    "local metrics $(range $S_LOCAL $N_LOCAL), evaluation $(range $S_EVAL $N_EVAL)"
log "sizes: error model $N_EM, FRR training $N_TRAIN, RSSM $N_RSSM, source $N_SRC, thresholds $N_THR, tune $N_TUNE," \
    "local $N_LOCAL, evaluation $N_EVAL episodes; FRR $FRR_STEPS, RSSM $RSSM_STEPS, peers $PEER_STEPS steps;" \
    "label rounds 0..$ROUNDS; $WORKERS workers"
q() { "$@" --json > "$OUT/.last.json" || { log "failed: $*"; exit 1; }; }  # a stage's JSON summary

# 1. the estimator's error model, measured on rendered frames
[ -f "$OUT/error_model.json" ] || q cerevla-data calibrate-error-model --episodes "$N_EM" --seed "$S_EM" \
  --out "$OUT/error_model.json" "${RUN_ON[@]}"
PERCEPTION="error_model:$OUT/error_model.json"
log "perception: $PERCEPTION (a calibrated stand-in for the rendered estimator; see benchmarks/bench_error_model.py)"

collect() {  # NAME MODE SEED N [extra]
  local name=$1 mode=$2 seed=$3 n=$4; shift 4
  [ -f "$OUT/$name/meta/cerevla.json" ] && [ -f "$OUT/$name.parquet" ] && return
  rm -rf "$OUT/$name"
  q cerevla-data collect --mode "$mode" --episodes "$n" --seed "$seed" --perception.source "$PERCEPTION" --out "$OUT/$name" \
    "${RUN_ON[@]}" "$@"
  q cerevla-data convert "$OUT/$name" --out "$OUT/$name.parquet"
}
label() {  # FRAMES OUT H1
  [ -f "$OUT/$2.parquet" ] || q cerevla-data label "$OUT/$1.parquet" --out "$OUT/$2.parquet" --governor.h1 "$3"
}
fit() { [ -f "$OUT/$2/h5.json" ] || q cerevla-models fit-h5 "$OUT/$1.parquet" --out "$OUT/$2" --folds "$FOLDS"; }  # FOLDS=0: no CV report

# 2. FRR from nominal episodes with the expert's chunks (the supervision), then its ONNX graph
collect train base "$S_TRAIN" "$N_TRAIN"
[ -f "$OUT/frr/model.safetensors" ] || q cerevla-models train-frr "$OUT/train.parquet" --out "$OUT/frr" --steps "$FRR_STEPS"
q cerevla-models export "$OUT/frr"
FRR=(--residual.type=frr --residual.path="$OUT/frr")
# the peers' learned pieces, on the same nominal episodes
[ -f "$OUT/dynamics/model.safetensors" ] || q cerevla-models train-dynamics "$OUT/train.parquet" --out "$OUT/dynamics" --steps "$PEER_STEPS"
[ -f "$OUT/handoff/model.safetensors" ] || q cerevla-models train-handoff "$OUT/train.parquet" --out "$OUT/handoff" --steps "$PEER_STEPS"

# 3. the learned H1 on its own seeds: the RSSM learns the consequences of corrected actions
collect rssm_train frr_mod "$S_RSSM" "$N_RSSM" "${FRR[@]}"
[ -f "$OUT/rssm/model.safetensors" ] || q cerevla-models train-rssm "$OUT/rssm_train.parquet" --out "$OUT/rssm" --steps "$RSSM_STEPS"
q cerevla-models export "$OUT/rssm"
RSSM="rssm:$OUT/rssm"
log "H1: $RSSM (learned); the geometric H1 runs as its own Table II row"

# 4-5. the label loop: round 0 under frr_mod, round r under cerevla governed by round r - 1
tune() {  # THRESHOLDS_IN OUT_DIR SEED H5 H1 ROWS
  [ -f "$OUT/$2/thresholds.json" ] || q cerevla-eval tune --governor.thresholds "$OUT/$1" --out "$OUT/$2" --seed "$3" \
      --episodes "$N_TUNE" --h5 "$OUT/$4" --governor.h1 "$5" --modes "$6" "${FRR[@]}" --perception.source "$PERCEPTION" \
      "${RUN_ON[@]}" --resume
}
ROWS=${ROWS:-h1_only,h5_only,h1_h5,cerevla}  # the governed rows that get thresholds (and a tune)
GOVERN=()
THRESHOLDS=()
for r in $(seq 0 "$ROUNDS"); do
  off=$(( 1000 * r ))
  if [ "$r" = 0 ]; then mode=frr_mod; else mode=cerevla; fi
  collect "source_r$r" "$mode" $(( S_SRC + off )) "$N_SRC" "${FRR[@]}" "${GOVERN[@]}"
  label "source_r$r" "source_r${r}_labels" "$RSSM"
  fit "source_r${r}_labels" "h5_r$r"
  collect "thresholds_r$r" "$mode" $(( S_THR + off )) "$N_THR" "${FRR[@]}" "${GOVERN[@]}"
  label "thresholds_r$r" "thresholds_r${r}_labels" "$RSSM"
  [ -f "$OUT/thresholds_r$r.json" ] || q cerevla-models choose-thresholds "$OUT/thresholds_r${r}_labels.parquet" \
      --h5 "$OUT/h5_r$r/h5.json" --min_br 0.9 --rows "$ROWS" --out "$OUT/thresholds_r$r.json"
  thr="thresholds_r$r.json"
  if [ "$r" = "$ROUNDS" ] || [ "$TUNE_EVERY_ROUND" = 1 ]; then  # the closed-loop choice (the last round's at least)
    tune "thresholds_r$r.json" "tune_r$r" $(( S_TUNE + off )) "h5_r$r/h5.json" "$RSSM" "$ROWS"
    thr="tune_r$r/thresholds.json"
  fi
  log "round $r ($mode): H5 $OUT/h5_r$r, thresholds $OUT/$thr"
  GOVERN=(--h5 "$OUT/h5_r$r" --governor.thresholds "$OUT/$thr")
  THRESHOLDS[$r]="$OUT/$thr"
  last=$r
done
H5="$OUT/h5_r$last/h5.json" THR="${THRESHOLDS[$last]}"

# 6. H1 geometric: the last round's episodes labelled with the geometric H1, its own contract and thresholds
if [ "$GEOMETRIC" = 1 ]; then
  label "source_r$last" "source_geometric_labels" geometric
  fit source_geometric_labels h5_geometric
  label "thresholds_r$last" "thresholds_geometric_labels" geometric
  [ -f "$OUT/thresholds_geometric.json" ] || q cerevla-models choose-thresholds "$OUT/thresholds_geometric_labels.parquet" \
      --h5 "$OUT/h5_geometric/h5.json" --min_br 0.9 --rows h1_only --out "$OUT/thresholds_geometric.json"
  tune thresholds_geometric.json tune_geometric $(( S_TUNE + 1000 * last )) h5_geometric/h5.json geometric h1_only
fi

# 7. local metrics on other episodes of the policy as it is evaluated: cerevla with the last round's H5
collect local cerevla "$S_LOCAL" "$N_LOCAL" "${FRR[@]}" "${GOVERN[@]}"
label local local_labels "$RSSM"
[ "$GEOMETRIC" = 1 ] && label local local_geometric_labels geometric

# 8. the paired evaluation, the H1-geometric row beside it, 9. the stand-in ablation on the same seeds
EVAL=(--episodes "$N_EVAL" --seed "$S_EVAL" --perception.source "$PERCEPTION" "${RUN_ON[@]}" --resume)  # a rerun continues
if [ "$GEOMETRIC" = 1 ]; then
  cerevla-eval --modes h1_only "${FRR[@]}" --h5 "$OUT/h5_geometric/h5.json" --governor.h1 geometric \
    --governor.thresholds "$OUT/tune_geometric/thresholds.json" --labels "$OUT/local_geometric_labels.parquet" \
    "${EVAL[@]}" --out "$OUT/report_h1_geometric" --json > "$OUT/summary_h1_geometric.json" || { log "failed: H1 geometric"; exit 1; }
fi
for r in $(seq 0 $(( last - 1 ))); do  # what each round changed, in closed loop: the earlier rounds' governor
  q cerevla-eval --modes cerevla "${FRR[@]}" --h5 "$OUT/h5_r$r/h5.json" --governor.thresholds "${THRESHOLDS[$r]}" \
    "${EVAL[@]}" --out "$OUT/report_r$r"
done
if [ "$ANCHORS" = 1 ]; then  # the tune stage's starting point, on the same seeds
  q cerevla-eval --modes cerevla "${FRR[@]}" --h5 "$H5" --governor.thresholds "$OUT/thresholds_r$last.json" \
    "${EVAL[@]}" --out "$OUT/report_anchors"
fi
if [ "$STANDIN" = 1 ]; then
  q cerevla-eval --modes base,frr,cerevla --residual.type=noisy_expert --h5 "$H5" --governor.thresholds "$THR" "${EVAL[@]}" \
    --out "$OUT/report_standin"
fi
cerevla-eval --modes "$MODES" "${FRR[@]}" --h5 "$H5" --governor.thresholds "$THR" --labels "$OUT/local_labels.parquet" \
  --vla_corrector.dynamics "$OUT/dynamics" --future_rtc.handoff "$OUT/handoff" \
  "${EVAL[@]}" --out "$OUT/report" --json > "$OUT/summary_main.json" || { log "failed: evaluation"; exit 1; }
if [ "$RENDERED" = 1 ]; then  # 10. the same models and seeds with the estimator on the rendered cameras
  q cerevla-eval --modes "${RENDERED_MODES:-base,frr,frr_mod,cerevla}" "${FRR[@]}" --h5 "$H5" --governor.thresholds "$THR" \
    --episodes "$N_EVAL" --seed "$S_EVAL" --perception.source estimator "${RUN_ON[@]}" --resume --out "$OUT/report_rendered"
fi
log "report: $OUT/report/report.md (H1 geometric: $OUT/report_h1_geometric/report.md)"
python - "$OUT" "$last" "${THRESHOLDS[@]}" <<'PY' > "$OUT/summary.json"
# The evaluation's summary, with the H1-geometric row and what each label round changed beside it.
import json, os, sys
import polars as pl
from cerevla_deploy.evaluation.report import governor_tests, source_agreement
from cerevla_models.metrics import paired_test
out, last, thresholds = sys.argv[1], int(sys.argv[2]), sys.argv[3:]
def summary(name):
    return json.loads(open(f"{out}/{name}").read().splitlines()[-1])
main = summary("summary_main.json")
episodes = pl.read_parquet(f"{out}/report/episodes.parquet")
ref = episodes.filter(pl.col("mode") == "frr_mod")
def vs_frr_mod(report, mode):  # a row of its own run, paired with the main run's frr_mod (and base)
    ep = pl.read_parquet(f"{out}/{report}/episodes.parquet").filter(pl.col("mode") == mode)
    both = pl.concat([episodes.filter(pl.col("mode").is_in(["base", "frr_mod"])), ep.select(episodes.columns)])
    return governor_tests(both, [m for m in ("base", "frr_mod") if m in set(episodes["mode"])] + [mode]).get(mode)
if os.path.exists(f"{out}/summary_h1_geometric.json"):
    geo = summary("summary_h1_geometric.json")
    main["h1_geometric"] = {k: geo.get(k) for k in ("modes", "local_by_mode", "governors", "h1", "out")}
    main["h1_geometric"]["vs_frr_mod"] = vs_frr_mod("report_h1_geometric", "h1_only")
if os.path.exists(f"{out}/report_anchors/episodes.parquet"):
    main["anchors"] = {"governor": json.loads(open(f"{out}/thresholds_r{last}.json").read())["rows"]["cerevla"]["governor"],
                       "cerevla_vs_frr_mod": vs_frr_mod("report_anchors", "cerevla")}
rounds = {}
for r in range(last + 1):
    h5 = json.loads(open(f"{out}/h5_r{r}/h5.json").read())
    ep = episodes if r == last else pl.read_parquet(f"{out}/report_r{r}/episodes.parquet")
    t = paired_test(ref, ep.filter(pl.col("mode") == "cerevla"), "frr_mod").as_dict() if ref.height else None
    rounds[r] = {"collection": h5["contract"].get("collection"), "training": h5.get("training"), "cv": h5.get("cv"),
                 "governor": json.loads(open(thresholds[r]).read())["governor"],
                 "cerevla_vs_frr_mod": t}
main["rounds"] = rounds
if os.path.exists(f"{out}/report_rendered/episodes.parquet"):  # the rendered estimator against its stand-in, seed by seed
    rendered = pl.read_parquet(f"{out}/report_rendered/episodes.parquet")
    main["rendered"] = {"by_mode": source_agreement(episodes, rendered),
                        "governors": governor_tests(rendered, rendered["mode"].unique().to_list())}
print(json.dumps(main, sort_keys=True))
PY
tail -n 1 "$OUT/summary.json"
