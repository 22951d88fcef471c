#!/usr/bin/env bash
# The future-work study and what follows it (issue 15), on a 2-core machine, resumable:
# rerun this script after any stop (a killed session, Ctrl-C) and every stage goes on from its
# checkpoints or is skipped when done. One torch thread per process, two lanes at most.
#
#   nohup experiments/future_work_pipeline.sh >> runs/study/pipeline.log 2>&1 &
#
# 1. the study: 48 trials x 40k agent steps, halving, TPE, two workers of 8 (both cores);
# 2. publish it (experiments/results/future_work/) and export the best trial
#    (conf/experiment/best/future_work.yaml);
# 3. then two lanes side by side, one core each:
#    A: validate the top 3 on 5 fresh seeds to 150k agent steps (450k frames), one population
#       (the trials' own overrides bring paper_normal's env settings and bf16);
#    B: the SB3 TD3 baselines, rl-zoo settings, 300k frames, 20-episode evals: 3 seeds on our
#       env settings ("same") and 3 on the raw env; Hardcore, 3 seeds to 1200 episodes in one
#       population (resumable); then PBT over the study's keys (sweeps/pbt_future_work.yaml,
#       8 members x 150k agent steps, resumable);
# 4. PBT against the validated winner (experiments/results/pbt_vs_static/).
# By this machine's rates (about 32 member steps/s per core in bf16) lane A is ~20 h of one
# core and lane B ~20 h (SB3 ~4 h, Hardcore ~6 h, PBT ~10 h): several sessions.
set -uo pipefail
REPO="$(cd "$(dirname "$0")/.." && pwd)"
RUNS="${RUNS:-$REPO/runs/study}"
BIN="$REPO/.venv/bin"
ST="sqlite:///$RUNS/optuna.db"
export MLFLOW_TRACKING_URI="sqlite:///$RUNS/mlflow.db"
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
mkdir -p "$RUNS" && cd "$RUNS" || exit 1
say() { echo "$(date -Is) $*"; }

say "stage 1: the study"
"$BIN/tatd3" sweep "$REPO/sweeps/future_work.yaml" population=8 workers=2 n_trials=48 threads=1 \
  storage="$ST" out="$RUNS/future_work" tracking.uri="$MLFLOW_TRACKING_URI" train.progress=false \
  || { say "the study stopped (rc $?); rerun this script to go on"; exit 1; }

say "stage 2: publish the study and export its best trial"
"$BIN/python" "$REPO/experiments/publish_study.py" future_work --storage "$ST" \
  --tracking "$MLFLOW_TRACKING_URI" --out "$REPO/experiments/results/future_work" || exit 1
"$BIN/tatd3" best study=future_work storage="$ST" top=10 || exit 1

lane_a() {
  local done_csv
  done_csv=$(ls "$RUNS"/runs/sweeps/future_work/validate-*/validation.csv 2>/dev/null | head -1)
  if [ -n "$done_csv" ]; then say "lane A: validation done: $done_csv"; return 0; fi
  local plan
  plan=$(ls -d "$RUNS"/runs/sweeps/future_work/validate-*/validation_plan.json 2>/dev/null | head -1)
  if [ -n "$plan" ]; then
    say "lane A: validation resumes $(dirname "$plan")"
    "$BIN/tatd3" best study=future_work storage="$ST" validate=true resume="$(dirname "$plan")"
  else
    say "lane A: validation starts"
    "$BIN/tatd3" best study=future_work storage="$ST" validate=true seeds=5 top=3 \
      test_episodes=100 train.total_steps=150000 \
      train.max_episodes=null train.eval_episodes=20 train.threads=1 \
      tracking.uri="$MLFLOW_TRACKING_URI"
  fi
  say "lane A: rc $?"
}

sb3_protocol() {  # the eval episodes a finished SB3 run used (10 before they were recorded)
  "$BIN/python" -c 'import json, sys; print(json.load(open(sys.argv[1])).get("eval_episodes", 10))' "$1"
}

lane_b() {
  local job
  # Every run on the validation's protocol: a 20-episode eval every 15k frames. A finished run
  # on another protocol is kept beside, as <dir>_eval<N>.
  for job in "same 2" "same 0" "same 1" "raw 0" "raw 1" "raw 2"; do
    set -- $job
    local out="$RUNS/sb3_$1_s$2"
    if [ -f "$out/summary.json" ]; then
      local eps
      eps=$(sb3_protocol "$out/summary.json")
      [ "$eps" = 20 ] && continue
      mv "$out" "${out}_eval$eps"
    fi
    rm -rf "$out"  # an SB3 run has no checkpoint: a killed one starts again
    say "lane B: SB3 $1 seed $2 starts"
    "$BIN/python" "$REPO/experiments/baselines/sb3_td3.py" --env-settings "$1" --steps 300000 \
      --seed "$2" --eval-every 15000 --eval-episodes 20 --threads 1 --out "$out"
    say "lane B: SB3 $1 seed $2 rc $?"
  done
  # Hardcore (item 6): 3 seeds to 1200 episodes as one population, resumable.
  local hc="$RUNS/hardcore_pop3"
  if ls "$hc"/m*/summary.json >/dev/null 2>&1; then
    say "lane B: Hardcore done"
  elif ls "$hc"/m*/checkpoints/latest.pt >/dev/null 2>&1; then
    say "lane B: Hardcore resumes"
    "$BIN/tatd3" train resume="$hc"
    say "lane B: Hardcore rc $?"
  else
    say "lane B: Hardcore starts"
    rm -rf "$hc"  # killed before its first checkpoint: nothing to keep
    "$BIN/tatd3" train +experiment=paper_hardcore 'train.seeds=[0,1,2]' train.progress=false \
      hydra.run.dir="$hc" tracking.uri="$MLFLOW_TRACKING_URI"
    say "lane B: Hardcore rc $?"
  fi
  say "lane B: PBT over the future-work keys"
  "$BIN/tatd3" sweep "$REPO/sweeps/pbt_future_work.yaml" threads=1 storage="$ST" \
    out="$RUNS/runs/sweeps" tracking.uri="$MLFLOW_TRACKING_URI" train.progress=false
  say "lane B: PBT rc $?"
}

lane_a &
lane_b &
wait
validation=$(ls -d "$RUNS"/runs/sweeps/future_work/validate-*/ 2>/dev/null | head -1)
if [ -n "$validation" ] && [ -f "$validation/validation.csv" ] \
   && [ -d "$RUNS/runs/sweeps/pbt_future_work/pbt" ]; then
  say "stage 4: PBT against the validated winner"
  "$BIN/python" "$REPO/experiments/pbt_vs_static.py" --pbt "$RUNS/runs/sweeps/pbt_future_work/pbt" \
    --static "$validation" --out "$REPO/experiments/results/pbt_vs_static"
fi
say "pipeline: every stage has run"
