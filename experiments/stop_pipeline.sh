#!/usr/bin/env bash
# Stop experiments/future_work_pipeline.sh before a deadline (a session's or a job's end) so
# that nothing is lost: at <from> (epoch seconds) no new stage starts (the pipeline scripts are
# killed) and every tatd3 run of the pipeline gets SIGUSR1, which makes it write a checkpoint
# at its next step (a population) or episode end (a solo run) and stop, resumable; whatever
# still runs at <hard> gets SIGTERM (it stops as after Ctrl-C: resumable from its last
# checkpoint). Rerunning the pipeline then resumes every stage. Then it snapshots the unfinished
# runs into experiments/results/in_progress/ (experiments/snapshot_progress.sh).
#
#   nohup experiments/stop_pipeline.sh $(date -d '+160 min' +%s) $(date -d '+172 min' +%s) \
#     >> runs/study/pipeline.log 2>&1 &
{ # the whole script is read before it runs: editing this file cannot upset a running copy
set -uo pipefail
[ $# -eq 2 ] || { echo "usage: $0 <from epoch s> <hard epoch s>" >&2; exit 2; }
REPO="$(cd "$(dirname "$0")/.." && pwd)"
RUNS="${RUNS:-$REPO/runs/study}"
from=$1 hard=$2
say() { echo "$(date -Is) stop_pipeline: $*"; }
runs() { pgrep -f "tatd3 (train|best|sweep) .*$RUNS" ; }

while [ "$(date +%s)" -lt "$from" ]; do sleep 20; done
say "no new stage starts; SIGUSR1 to every run (checkpoint, then stop)"
pkill -f "future_work_pipeline.sh" || true
pids=$(runs)
# shellcheck disable=SC2086  # several pids
[ -n "$pids" ] && kill -USR1 $pids
while [ "$(date +%s)" -lt "$hard" ] && [ -n "$(runs)" ]; do sleep 5; done
pids=$(runs)
if [ -n "$pids" ]; then
  say "still running at the hard stop: SIGTERM to $pids"
  # shellcheck disable=SC2086
  kill -TERM $pids
  for _ in $(seq 24); do [ -n "$(runs)" ] || break; sleep 5; done
else
  say "every run stopped at a checkpoint"
fi
# Where they stand, into experiments/results/in_progress/ (commit it): runs/ may not outlive
# this checkout.
RUNS="$RUNS" "$REPO/experiments/snapshot_progress.sh"
exit
}
