#!/usr/bin/env bash
# The future-work study and what follows it (issue 15), on a 2-core machine, resumable:
# rerun this script after any stop (a killed session, Ctrl-C) and every stage goes on from its
# checkpoints or is skipped when done. One torch thread per process, two lanes at most.
#
#   date -d '+175 min' +%s > runs/study/stop_at   # when this session ends (optional)
#   nohup experiments/future_work_pipeline.sh >> runs/study/pipeline.log 2>&1 &
#   nohup experiments/stop_pipeline.sh <from epoch s> <hard epoch s> >> runs/study/pipeline.log 2>&1 &
#
# With runs/study/stop_at, a run that cannot resume (SB3) starts only if it can finish before
# then; lane B trains the resumable ones (Hardcore, PBT) meanwhile.
#
# 1. the study: 48 trials x 40k agent steps, halving, TPE, two workers of 8 (both cores);
# 2. publish it (experiments/results/future_work/) and export the best trial
#    (conf/experiment/best/future_work.yaml);
# 3. then two lanes side by side, one core each:
#    A: validate the top 3 on 5 fresh seeds to 150k agent steps (450k frames), one population
#       (the trials' own overrides bring paper_normal's env settings; fp32, not the study's
#       bf16: it runs on whatever CPU a session gets, and bf16 is 12x slower where it is
#       emulated); then the validated winner on 5 seeds with the 300-episode protocol, as TATD3 and in TD3 mode
#       (lane B takes the TD3 one if it gets there first);
#    B: the SB3 TD3 baselines, rl-zoo settings, 300k frames, 20-episode evals: 3 seeds on our
#       env settings ("same") and 3 on the raw env; Hardcore, 3 seeds to 1200 episodes in one
#       population (resumable); then PBT over the study's keys (sweeps/pbt_future_work.yaml,
#       8 members x PBT_STEPS=40000 agent steps, resumable; the spec's 93,750, the
#       validation's 5 x 150k in all, take more than a session); then
#       the tuned TD3 mode runs if lane A has not started them; lane A takes PBT once its own
#       runs are done (whichever lane gets there first: a lock), so both cores train; when
#       lane B finds PBT on one thread in lane A after Hardcore, PBT stops at a checkpoint and
#       goes on in lane B on both threads;
# 4. PBT against the validated winner at the same total frames
#    (experiments/results/pbt_vs_static/).
# Every finished run is published into experiments/results/ (normal_sb3_{same,raw}_s<seed>,
# future_work_validate_t<trial>_s<seed> with future_work/validation.csv, normal_tuned_s<seed>,
# normal_tuned_td3_s<seed>, hardcore_tatd3_s<seed>, pbt_future_work_s<member>) and the
# published MLflow store; commit them.
# Cost, one core per lane: in bf16 on a Zen 4 (session 11) the validation trained about 41
# member steps/s (~15 h); in fp32 on a Zen 2 (2026-12-16, beside the other lane) about 19
# (~31 h), and Hardcore's 3 members ~18 (its status line: ~9 h left at episode 300). Then PBT
# (~5 h on the Zen 4) and the two 5-seed runs (~3 h each): many sessions, each of which must
# find runs/ as the last one left it.
{ # the whole script is read before it runs: editing this file cannot upset a running copy
set -uo pipefail
REPO="$(cd "$(dirname "$0")/.." && pwd)"
RUNS="${RUNS:-$REPO/runs/study}"
BIN="$REPO/.venv/bin"
ST="sqlite:///$RUNS/optuna.db"
export MLFLOW_TRACKING_URI="sqlite:///$RUNS/mlflow.db"
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
mkdir -p "$RUNS" && cd "$RUNS" || exit 1
say() { echo "$(date -Is) $*"; }
# shellcheck source=experiments/pipeline_runs.sh
. "$REPO/experiments/pipeline_runs.sh"  # member_runs, validation_runs, pbt_runs: dirs and names

PUBLISHED="$REPO/experiments/results/future_work"
if [ ! -f "$RUNS/optuna.db" ] && [ -f "$PUBLISHED/optuna.db" ]; then
  # A new checkout (runs/ is not in git): the study goes on from its published storage.
  cp "$PUBLISHED/optuna.db" "$RUNS/optuna.db" && touch "$RUNS/future_work.published"
  say "the study's storage comes from $PUBLISHED/optuna.db"
fi
# Published (its trials table committed) is done, even where its storage is gone: lane A then
# waits for $PUBLISHED/optuna.db.
[ -f "$PUBLISHED/trials.csv" ] && touch "$RUNS/future_work.published"
if [ -f "$RUNS/future_work.published" ]; then
  say "stage 1: the study is done and published"
else
say "stage 1: the study"
"$BIN/tatd3" sweep "$REPO/sweeps/future_work.yaml" population=8 workers=2 n_trials=48 threads=1 \
  storage="$ST" out="$RUNS/future_work" tracking.uri="$MLFLOW_TRACKING_URI" train.progress=false \
  || { say "the study stopped (rc $?); rerun this script to go on"; exit 1; }
fi

if [ -f "$RUNS/future_work.published" ]; then
  say "stage 2: the study is published"
else
  say "stage 2: publish the study and export its best trial"
  "$BIN/python" "$REPO/experiments/publish_study.py" future_work --storage "$ST" \
    --tracking "$MLFLOW_TRACKING_URI" --out "$REPO/experiments/results/future_work" || exit 1
  "$BIN/tatd3" best study=future_work storage="$ST" top=10 || exit 1
  touch "$RUNS/future_work.published"
fi

# publish <run dir> <name>: experiments/results/<name>/ and the published MLflow store, once
# per finished run (a marker in the run dir, written when publish.py has done all of it).
publish() {
  [ -f "$1/summary.json" ] && [ ! -f "$1/published_as_$2" ] || return 0
  # A validation run restored from its published folder (no checkpoints): published already.
  [ -d "$1/checkpoints" ] || return 0
  if "$BIN/python" "$REPO/experiments/publish.py" run "$1" "$2" </dev/null >/dev/null; then
    touch "$1/published_as_$2"
    say "published $1 as experiments/results/$2"
  else
    say "publishing $1 as $2 failed"
  fi
}

publish_members() {  # publish_members <population dir> <prefix>: <prefix>_s<seed> each
  local d n
  while IFS=$'\t' read -r d n; do publish "$d" "$n"; done < <(member_runs "$1" "$2")
}

all_done() {  # every member dir of the population dir $1 has its summary.json
  local m n=0
  for m in "$1"/m*/; do
    [ -f "$m/summary.json" ] || return 1
    n=$((n + 1))
  done
  [ "$n" -gt 0 ]
}

# population <label> <dir> <threads> <train args...>: train a population into <dir> on
# <threads> torch threads, or resume it from its checkpoints (on <threads>: a resume may
# change them), or skip it when every member has its summary.json.
population() {
  local label="$1" dir="$2" threads="$3"
  shift 3
  if all_done "$dir"; then
    say "$label: done"
    return 0
  elif ls "$dir"/m*/checkpoints/latest.pt >/dev/null 2>&1; then
    say "$label: resumes on $threads thread(s)"
    "$BIN/tatd3" train resume="$dir" train.threads="$threads"
  else
    say "$label: starts on $threads thread(s)"
    rm -rf "$dir"  # killed before its first checkpoint: nothing to keep
    "$BIN/tatd3" train "$@" train.threads="$threads" train.progress=false hydra.run.dir="$dir" \
      tracking.uri="$MLFLOW_TRACKING_URI"
  fi
  local rc=$?
  say "$label: rc $rc"
  return "$rc"  # non-zero (stopped on a signal, or failed): the lane does not go on past it
}

publish_validation() {  # publish_validation <validation dir>: its table and its 15 runs
  local d n
  mkdir -p "$REPO/experiments/results/future_work"
  cp "$1/validation.csv" "$REPO/experiments/results/future_work/validation.csv"
  while IFS=$'\t' read -r d n; do publish "$d" "$n"; done < <(validation_runs "$1")
}

# validation_chunk <validation dir>: how many of its runs (the cheapest first, as chunk=
# picks them) fit before runs/study/stop_at, at the rate its last finished part trained
# (batch rows x agent steps per second: the sum of its runs' costs over their wall time),
# else RATE_A per thread (default 8000: the 15-member fp32 validation trained ~10,600 on one
# Zen 2 core; a 3-member part ~18,000 on one Zen 3 core); at least 1 (a run that does not fit
# checkpoints and goes on if runs/ outlives the session); 0 (all) without a stop_at.
validation_chunk() {
  [ -f "$RUNS/stop_at" ] || { echo 0; return; }
  "$BIN/python" - "$1" "$(cat "$RUNS/stop_at")" "${THREADS_A:-1}" "${RATE_A:-8000}" <<'PY'
import json, sys, time
from pathlib import Path

where, stop = Path(sys.argv[1]), float(sys.argv[2])
threads, rate = int(sys.argv[3]), float(sys.argv[4]) * (1 + 0.6 * (int(sys.argv[3]) - 1))
plan = json.loads((where / "validation_plan.json").read_text())
costs = plan.get("costs")
if not costs:
    print(0)
    sys.exit()
cost = dict(zip(plan["dirs"], costs))
part = where / "population.json"
if part.is_file():  # the last part, if it finished here: its own rate
    members = json.loads(part.read_text())["members"]
    if all(m["state"] == "finished" for m in members):
        walls = [m["summary"]["wall_s"] for m in members]
        rate = sum(cost[Path(m["dir"]).name] for m in members) / max(walls)
left = sorted(c for d, c in cost.items() if not (where / d / "summary.json").exists())
budget = 0.85 * (stop - time.time()) * rate
n, spent = 0, 0
for c in left:
    if spent + c > budget:
        break
    n, spent = n + 1, spent + c
print(max(n, 1))
PY
}

# validation_dir: this checkout's validation dir, or one restored from the committed plan
# (experiments/results/future_work/validation_plan.json) and the runs published so far; empty
# when the validation has not started.
validation_dir() {
  local plan id
  plan=$(ls -d "$RUNS"/runs/sweeps/future_work/validate-*/validation_plan.json 2>/dev/null | head -1)
  if [ -z "$plan" ] && [ -f "$PUBLISHED/validation_plan.json" ]; then
    id=$("$BIN/python" -c 'import json, sys; print(json.load(open(sys.argv[1])).get("id", "restored"))' \
      "$PUBLISHED/validation_plan.json")
    "$BIN/python" "$REPO/experiments/publish.py" restore-validation \
      "$PUBLISHED/validation_plan.json" "$RUNS/runs/sweeps/future_work/validate-$id" </dev/null >&2 \
      || return 1
    plan="$RUNS/runs/sweeps/future_work/validate-$id/validation_plan.json"
  fi
  [ -n "$plan" ] && dirname "$plan"
  return 0
}

publish_validation_runs() {  # each finished run of the validation dir $1, as it finishes
  local d n
  while IFS=$'\t' read -r d n; do publish "$d" "$n"; done < <(validation_runs "$1")
}

lane_a() {
  local v n
  v=$(validation_dir)
  if [ -z "$v" ]; then
    # The validation in chunks that each finish within a session (runs/ has not always outlived
    # one): a new checkout restores the finished runs from experiments/results/ and trains on.
    say "lane A: validation starts (chunk=${CHUNK_A:-1}, the cheapest runs first)"
    "$BIN/tatd3" best study=future_work storage="$ST" validate=true seeds=5 top=3 \
      test_episodes=100 train.total_steps=150000 \
      train.max_episodes=null train.eval_episodes=20 train.threads="${THREADS_A:-1}" \
      agent.precision=fp32 tracking.uri="$MLFLOW_TRACKING_URI" chunk="${CHUNK_A:-1}"
    say "lane A: rc $?"
    v=$(validation_dir)
    [ -n "$v" ] || { say "lane A: the validation did not start"; return 1; }
  fi
  cp -n "$v/validation_plan.json" "$PUBLISHED/validation_plan.json"
  # A part still training in a process that this script's earlier copy started (it was
  # restarted): wait for it (its runs are locked while it lives).
  while pgrep -f "tatd3 best study=future_work storage=$ST" >/dev/null; do
    sleep 30
  done
  publish_validation_runs "$v"
  while [ ! -f "$v/validation.csv" ]; do
    if [ -f "$RUNS/stop_at" ] && [ $(($(cat "$RUNS/stop_at") - $(date +%s))) -lt 900 ]; then
      say "lane A: under 15 min left before stop_at: no new chunk"
      return 1
    fi
    n=$(validation_chunk "$v")
    say "lane A: validation resumes $v (chunk=$n)"
    # It checkpoints every 2500 steps (the study's setting); train.checkpoint_every=N here
    # would change that. THREADS_A=2 gives it both cores where lane B has nothing left
    # to train (LANES=a).
    "$BIN/tatd3" best study=future_work storage="$ST" validate=true resume="$v" chunk="$n" \
      train.threads="${THREADS_A:-1}"
    local rc=$?
    say "lane A: rc $rc"
    publish_validation_runs "$v"
    [ "$rc" = 0 ] || return 1
  done
  local csv
  csv=$(ls "$RUNS"/runs/sweeps/future_work/validate-*/validation.csv 2>/dev/null | head -1)
  [ -n "$csv" ] || { say "lane A: no validation.csv; rerun this script"; return 1; }
  # Item 2's table (experiments/results/future_work/validation.csv) and every validation run
  # (future_work_validate_t<trial>_s<seed>, in the published store for the notebooks).
  publish_validation "$(dirname "$csv")"
  say "lane A: the validated winner: $(winner)"
  tuned "lane A" tatd3 "${THREADS_A:-1}" || return 1
  tuned "lane A" td3 "${THREADS_A:-1}" || return 1
  pbt "lane A"
}

winner() {  # the validated winner's overrides (validation.csv's rank 1); empty before that
  local csv
  csv=$(ls "$RUNS"/runs/sweeps/future_work/validate-*/validation.csv 2>/dev/null | head -1)
  [ -n "$csv" ] || return 0
  "$BIN/python" -c 'import sys, pandas as pd
r = pd.read_csv(sys.argv[1], dtype=str).iloc[0]
print(" ".join(f"{k}={r[k]}" for k in r.index if k.startswith("agent.")))' "$csv"
}

# tuned <lane> tatd3|td3 [threads] (items 4 and 5): the validated winner (its four values,
# fp32 as it was validated) on 5 seeds with the 300-episode protocol and 20-episode evals,
# one population on [threads] torch threads (default 1), then published as
# normal_tuned[_td3]_s<seed>. Lane A trains both after the
# validation; lane B takes the TD3 one when it gets there first (after PBT): a lock, held as
# long as the training runs, says which lane has it.
tuned() {
  local lane=$1 w dir=$RUNS/normal_tuned experiment=paper_normal label="tuned TATD3, 5 seeds"
  if [ "$2" = td3 ]; then
    dir=$RUNS/normal_tuned_td3 experiment=paper_normal_td3 label="tuned TD3 mode, 5 seeds"
  fi
  # Published (all 5 seeds in experiments/results/, committed) is done, even where runs/ is
  # gone (a new checkout, a new host): it is not trained again.
  local s published=1
  for s in 0 1 2 3 4; do
    [ -f "$REPO/experiments/results/$(basename "$dir")_s$s/summary.json" ] || published=0
  done
  [ "$published" = 0 ] || { say "$lane: $label: done and published"; return 0; }
  w=$(winner)
  [ -n "$w" ] || { say "$lane: $label waits for the validation's winner"; return 0; }
  (
    flock -n 9 || { say "$lane: $label: the other lane has it"; exit 0; }
    # shellcheck disable=SC2086  # $w is several overrides
    population "$lane: $label" "$dir" "${3:-1}" +experiment=$experiment $w agent.precision=fp32 \
      'train.seeds=[0,1,2,3,4]' train.eval_episodes=20
    rc=$?
    publish_members "$dir" "$(basename "$dir")"  # its finished members, even if it stopped
    exit "$rc"
  ) 9>"$dir.lock"
}

# pbt <lane>: PBT over the future-work keys (item 3; resumable: rerunning the sweep goes on
# from its members' checkpoints), on one thread. Lane A takes it once its own runs are done,
# lane B after Hardcore: a lock, held as long as the sweep runs, says which lane has it, so
# both cores train while Hardcore does.
# pbt <lane> [threads] [wait]: "wait" takes the lock once the other lane lets it go.
# Returns 3 where the other lane has it.
pbt() {
  local threads=${2:-1}
  (
    if [ "${3:-}" = wait ]; then
      flock -w 300 9 || { say "$1: PBT: the other lane did not let it go"; exit 3; }
    else
      flock -n 9 || { say "$1: PBT: the other lane has it"; exit 3; }
    fi
    say "$1: PBT over the future-work keys, $threads thread(s)"
    # Checkpoints every 5,000 steps (~30 min here), not every 20,000 (train's default, ~2 h):
    # a host lost without stop_pipeline.sh loses that much of all 8 members. It changes how
    # the run goes on, not what it learns (a run-only key: a resumed PBT takes another value
    # and ends with the same lineage and evals; checked on a 4-member PBT, 300 -> 200).
    # bf16 where the CPU has bf16 matmuls (avx512_bf16, amx_bf16): 2.2x fp32's member steps/s
    # for PBT's 8 members on 2 threads of a Zen 5 (75.1 against 33.7,
    # experiments/results/population_precision.json); fp32 where bf16 would be emulated
    # (~12x slower). The spec's 93,750 steps per member (the validation's 2.25M frames in all)
    # take ~3.1 h of both cores in bf16 there (65 member steps/s at first, 55 to 64 once the
    # leaders' batch of 1024 spread; 31 to 56 on a host with 10% to 80% steal), more than a
    # session, and a new host loses runs/: four starts were lost so. The published PBT has
    # PBT_STEPS=40000 (120k frames per member, a study trial's budget, 960k in all: ~1.4 h
    # at 65 member steps/s), against the static runs cut at that total (pbt_vs_static.py's
    # last row). A resume must pass what the start passed (the study refuses a changed
    # override), but for train.total_steps, which may extend or cut the budget.
    local precision=fp32
    "$BIN/python" -c 'import sys; from tatd3.process import native_bf16; sys.exit(0 if native_bf16() else 1)' \
      && precision=bf16
    "$BIN/tatd3" sweep "$REPO/sweeps/pbt_future_work.yaml" threads="$threads" storage="$ST" \
      out="$RUNS/runs/sweeps" tracking.uri="$MLFLOW_TRACKING_URI" train.progress=false \
      train.checkpoint_every=5000 agent.precision="$precision" \
      train.total_steps="${PBT_STEPS:-40000}"
    say "$1: PBT rc $?"
  ) 9>"$RUNS/pbt.lock"
}

# pbt_on_two_threads <lane>: Hardcore is done and lane A trains PBT on one thread while this
# core idles: PBT checkpoints and stops (SIGUSR1: lane A ends there), then goes on here on
# both cores (PBT's fp32 GEMMs are what bound it: about 1.6x on 2 threads).
pbt_on_two_threads() {
  local pid
  pid=$(pgrep -f "tatd3 sweep .*pbt_future_work.yaml threads=1 .*$RUNS") || return 0
  say "$1: PBT on one thread in lane A: it checkpoints, stops and goes on here on two"
  # shellcheck disable=SC2086  # one pid, or none
  kill -USR1 $pid
  pbt "$1" 2 wait
}

sb3_protocol() {  # the eval episodes a finished SB3 run used (10 before they were recorded)
  "$BIN/python" -c 'import json, sys; print(json.load(open(sys.argv[1])).get("eval_episodes", 10))' "$1"
}

minutes_left() {  # to the epoch second in $RUNS/stop_at (when the session ends), if there is one
  if [ -f "$RUNS/stop_at" ]; then
    echo $((($(cat "$RUNS/stop_at") - $(date +%s)) / 60))
  else
    echo 100000
  fi
}

sb3_runs() {  # the SB3 baselines not done yet; returns 1 when one had to wait for more time
  local job
  # Every run on the validation's protocol: a 20-episode eval every 15k frames. A finished run
  # on another protocol is kept beside, as <dir>_eval<N>.
  for job in "same 2" "same 0" "same 1" "raw 0" "raw 1" "raw 2"; do
    set -- $job
    local out="$RUNS/sb3_$1_s$2"
    # Published (in experiments/results/, committed) is done, even where this run dir is gone
    # (a new checkout: runs/ is not in git).
    if [ -f "$REPO/experiments/results/normal_sb3_$1_s$2/summary.json" ] \
       && [ "$(sb3_protocol "$REPO/experiments/results/normal_sb3_$1_s$2/summary.json")" = 20 ]; then
      continue
    fi
    if [ -f "$out/summary.json" ]; then
      local eps
      eps=$(sb3_protocol "$out/summary.json")
      if [ "$eps" = 20 ]; then
        publish "$out" "normal_sb3_$1_s$2"
        continue
      fi
      mv "$out" "${out}_eval$eps"
    fi
    # An SB3 run has no checkpoint: one killed at a session's end starts again, so it starts
    # only with time to finish (on this machine ~35 min "same", ~90 min raw, one core).
    local need=45
    [ "$1" = raw ] && need=100
    if [ "$(minutes_left)" -lt "$need" ]; then
      say "lane B: SB3 $1 seed $2 waits for a session with $need min left"
      return 1
    fi
    rm -rf "$out"
    say "lane B: SB3 $1 seed $2 starts"
    "$BIN/python" "$REPO/experiments/baselines/sb3_td3.py" --env-settings "$1" --steps 300000 \
      --seed "$2" --eval-every 15000 --eval-episodes 20 --threads 1 --out "$out"
    say "lane B: SB3 $1 seed $2 rc $?"
    publish "$out" "normal_sb3_$1_s$2"
  done
}

lane_b() {
  local waiting=0
  sb3_runs || waiting=1
  # Hardcore (item 6): 3 seeds to 1200 episodes as one population, resumable.
  # A Hardcore run stopped by hand (SIGUSR1/SIGTERM: it resumes) ends lane B here: PBT and
  # the tuned TD3 runs start only after Hardcore has finished.
  # Published (all 3 seeds in experiments/results/, committed) is done, even where runs/ is
  # gone (a new host): it is not trained again (~18 h of a core).
  if [ -f "$REPO/experiments/results/hardcore_tatd3_s0/summary.json" ] \
     && [ -f "$REPO/experiments/results/hardcore_tatd3_s1/summary.json" ] \
     && [ -f "$REPO/experiments/results/hardcore_tatd3_s2/summary.json" ]; then
    say "lane B: Hardcore, 3 seeds: done and published"
  else
    population "lane B: Hardcore, 3 seeds" "$RUNS/hardcore_pop3" "${THREADS_B:-1}" \
      +experiment=paper_hardcore 'train.seeds=[0,1,2]' || return 1
    publish_members "$RUNS/hardcore_pop3" hardcore_tatd3
  fi
  pbt "lane B" "${THREADS_B:-1}" || { [ $? = 3 ] && pbt_on_two_threads "lane B"; }
  tuned "lane B" td3
  [ "$waiting" = 0 ] || sb3_runs
}

# LANES=b THREADS_B=2 gives Hardcore both cores, then PBT (which waits for it).
# LANES=a or LANES=b runs one lane (e.g. to restart one while the other runs on); THREADS_A=2
# resumes the validation on 2 threads (when lane B is done: ~1.4-1.75x faster on the Zen 2;
# trial 57's solo run, batch 512, on a Zen 3: 25.0 steps/s on 2 threads, 16.0 on one).
LANES=${LANES:-ab}
case "$LANES" in *a*) lane_a & ;; esac
case "$LANES" in *b*) lane_b & ;; esac
wait
validation=$(ls -d "$RUNS"/runs/sweeps/future_work/validate-*/ 2>/dev/null | head -1)
if [ -z "$validation" ] || [ ! -f "$validation/validation.csv" ]; then
  # A checkout whose runs/ lacks the finished validation (another host ran it, or only lane B
  # ran here): its published runs, which hold the same summaries.
  validation=""
  [ -f "$PUBLISHED/validation.csv" ] && validation="$REPO/experiments/results"
fi
if [ -n "$validation" ] && [ -d "$RUNS/runs/sweeps/pbt_future_work/pbt" ]; then
  say "stage 4: PBT against the validated winner"
  "$BIN/python" "$REPO/experiments/pbt_vs_static.py" --pbt "$RUNS/runs/sweeps/pbt_future_work/pbt" \
    --static "$validation" --out "$REPO/experiments/results/pbt_vs_static"
  # The 8 members into the published store too (pbt_future_work_s<member>), for the
  # notebook's PBT section.
  while IFS=$'\t' read -r d n; do
    publish "$d" "$n"
  done < <(pbt_runs "$RUNS/runs/sweeps/pbt_future_work/pbt")
fi
say "pipeline: every stage has run"
exit
}
