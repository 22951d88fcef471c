# Sourced by future_work_pipeline.sh and snapshot_progress.sh: the pipeline's run dirs and the
# names they are published under (experiments/results/<name>/), one "<run dir><TAB><name>" line
# each, so that a snapshot and the final publication name a run the same way.

member_runs() {  # member_runs <population dir> <prefix>: <prefix>_s<seed> per member
  local m
  for m in "$1"/m*-s*/; do
    [ -d "$m" ] && printf '%s\t%s\n' "${m%/}" "$2_s$(basename "$m" | sed 's/.*-s//')"
  done
  return 0
}

validation_runs() {  # validation_runs <validation dir>: future_work_validate_t<trial>_s<seed>
  # from the plan's run names (publish.py's published_name, which restore-validation reads back)
  "$REPO/.venv/bin/python" "$REPO/experiments/publish.py" validation-runs "$1" </dev/null
}

pbt_runs() {  # pbt_runs <pbt dir>: pbt_future_work_s<member> (member p trains with seed p)
  local m
  for m in "$1"/m*/; do
    [ -d "$m" ] && printf '%s\t%s\n' "${m%/}" "pbt_future_work_s$(basename "$m" | sed 's/^m//')"
  done
  return 0
}
