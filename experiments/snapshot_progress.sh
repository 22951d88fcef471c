#!/usr/bin/env bash
# The pipeline's unfinished runs (experiments/future_work_pipeline.sh) as they stand at their
# last checkpoints, into experiments/results/in_progress/: per run the CSVs, progress.json,
# config and figure that `publish.py run` writes for a killed run (not its MLflow copy: the
# published store stays the finished runs'), its best.pt so far with a 100-episode test
# (eval_best.json), and table.md (`publish.py progress`); while PBT trains, its members so far
# against the validated winner cut at the same frames per run (pbt_vs_static/, `pbt_vs_static.py
# --unfinished`), whose table table.md ends with. runs/ is not
# in git and a new checkout has lost it before: this keeps the curves so far. Each snapshot
# replaces the last run by run where it is further (see below); a run that finished is
# published by the pipeline and left out here.
#
#   experiments/snapshot_progress.sh        # stop_pipeline.sh runs it once everything stopped
{ # the whole script is read before it runs: editing this file cannot upset a running copy
set -uo pipefail
REPO="$(cd "$(dirname "$0")/.." && pwd)"
RUNS="${RUNS:-$REPO/runs/study}"
OUT="${OUT:-$REPO/experiments/results/in_progress}"
PY="$REPO/.venv/bin/python"
export MLFLOW_TRACKING_URI="sqlite:///$RUNS/mlflow.db"
export OMP_NUM_THREADS=1
say() { echo "$(date -Is) snapshot: $*"; }

tmp=$(mktemp -d "$(dirname "$OUT")/.in_progress.XXXXXX") || exit 1
trap 'rm -rf "$tmp"' EXIT
n=0
# Each run's best.pt so far, and its test over TEST_EPISODES deterministic episodes (seeds 0..,
# as `tatd3 evaluate` plays them; eval_best.json); TEST_EPISODES=0 leaves the policies out.
TEST_EPISODES="${TEST_EPISODES:-100}"
test=()
[ "$TEST_EPISODES" -gt 0 ] && test=(--test-best --episodes "$TEST_EPISODES")

snap() {  # snap <run dir> <name>: an unfinished run with a checkpoint
  [ -f "$1/checkpoints/latest.pt" ] && [ ! -f "$1/summary.json" ] || return 0
  if "$PY" "$REPO/experiments/publish.py" --results "$tmp" run "$1" "$2" "${test[@]}" \
    </dev/null >/dev/null; then
    n=$((n + 1))
  else
    say "$1 as $2 failed"
  fi
}

# shellcheck source=experiments/pipeline_runs.sh
. "$REPO/experiments/pipeline_runs.sh"  # the names the pipeline publishes them under
while IFS=$'\t' read -r d name; do
  snap "$d" "$name"
done < <(
  member_runs "$RUNS/hardcore_pop3" hardcore_tatd3
  for v in "$RUNS"/runs/sweeps/future_work/validate-*/; do [ -d "$v" ] && validation_runs "${v%/}"; done
  pbt_runs "$RUNS/runs/sweeps/pbt_future_work/pbt"
  member_runs "$RUNS/normal_tuned" normal_tuned
  member_runs "$RUNS/normal_tuned_td3" normal_tuned_td3
)

# Per run, the further of this snapshot and the last: a checkout that lost runs/ starts its
# runs again, and their first checkpoints must not replace the last snapshot's further ones.
cpu="$("$PY" -c 'from tatd3.process import machine_name; print(machine_name())')"  # as runs name it
"$PY" "$REPO/experiments/publish.py" --results "$tmp" merge-progress "$OUT" --cpu "$cpu" \
  </dev/null | while read -r line; do say "$line"; done
if ! ls "$tmp"/*/progress.json >/dev/null 2>&1; then
  rm -rf "$OUT"
  say "no unfinished run; $OUT removed"
  exit 0
fi
{
  echo "# Runs in progress, $(date -u '+%Y-%m-%d %H:%M') UTC"
  echo
  echo "Written by \`experiments/snapshot_progress.sh\` from the last checkpoints of the"
  echo "unfinished runs of \`experiments/future_work_pipeline.sh\`; each row says when and on"
  echo "which CPU its checkpoint was read (a row of an earlier snapshot stays while it is further"
  echo "than the run that replaced it). Not results: the runs go on, and the pipeline publishes"
  echo "each into \`experiments/results/<name>/\` when it finishes."
  echo
  "$PY" "$REPO/experiments/publish.py" --results "$tmp" progress
} > "$tmp/table.md" || say "table.md failed"
rm -f "$tmp/mlflow.db"
rm -rf "$OUT.old"
[ -d "$OUT" ] && mv "$OUT" "$OUT.old"
mv "$tmp" "$OUT" && rm -rf "$OUT.old"
trap - EXIT
# PBT so far against the validated winner's published runs cut at the same frames per run.
if ls "$OUT"/pbt_future_work_s*/progress.json >/dev/null 2>&1 \
   && [ -f "$REPO/experiments/results/future_work/validation.csv" ]; then
  if (cd "$REPO" && "$PY" experiments/pbt_vs_static.py --unfinished --pbt "${OUT#"$REPO"/}" \
        --members 'pbt_future_work_s*' --static experiments/results \
        --out "${OUT#"$REPO"/}/pbt_vs_static" </dev/null >/dev/null 2>&1); then
    {
      echo
      echo "## PBT so far against the validated winner"
      echo
      echo "The PBT members above against the validated winner's 5 published runs, also cut"
      echo "at PBT's frames per run so far (\`experiments/pbt_vs_static.py --unfinished\`; the"
      echo "command is in [\`sources.json\`](pbt_vs_static/sources.json), the curves in"
      echo "[\`curves.png\`](pbt_vs_static/curves.png)). Not the result: PBT trains on."
      echo
      cat "$OUT/pbt_vs_static/table.md"
    } >> "$OUT/table.md"
  else
    say "pbt_vs_static.py failed"
  fi
fi
say "$n unfinished runs read now; $(ls "$OUT"/*/progress.json | wc -l) in $OUT"
exit
}
