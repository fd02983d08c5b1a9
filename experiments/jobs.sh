# Sourced by the batch scripts: runs their `lifelongpr run` commands JOBS at a time.
#   JOBS=N bash experiments/head_to_head.sh ...    N runs at once (default 1: one after the other)
#   THREADS=T                                      torch threads of each run (default: the
#                                                  machine's cores / N, at least 1; with JOBS=1
#                                                  unset, the run's own default)
# The committed results ran two at a time on two cores, one thread each, as JOBS=2 does there. A batch loop calls
#   wait_for_slot               before it chooses a run's base model, so that the choice is made
#                               when the run starts: a base that a running job trains is taken
#                               once its file is written (atomically, when that first stage ends),
#                               then
#   start_job COMMAND [ARG...]  which runs it (in the background when JOBS > 1), and
#   finish_jobs                 before its report: waits for every job; if one failed, the batch
#                               stops there with status 1 (the others finish first, so that
#                               nothing they wrote is cut off; rerunning resumes them all).
# With JOBS=1 a failed run stops the batch at once, as `set -e` does. A base is shared when its
# file exists as the slot opens: keep JOBS at most the number of seeds, or the runs that would
# load a base still in training train their own (the same model on the same machine and thread
# count, at the cost of its training). Stopping the batch (SIGINT, SIGTERM, SIGHUP) stops its
# runs too: each finishes the checkpoint it is writing, and a rerun resumes them.
jobs_limit=${JOBS:-1}
if ! [[ $jobs_limit =~ ^[1-9][0-9]*$ ]]; then
  echo "JOBS=$jobs_limit: expected a positive integer (the number of runs at once)" >&2
  exit 2
fi
jobs_threads=${THREADS:-}
if [ -n "$jobs_threads" ] && ! [[ $jobs_threads =~ ^[1-9][0-9]*$ ]]; then
  echo "THREADS=$jobs_threads: expected a positive integer (torch threads a run)" >&2
  exit 2
fi
if [ -z "$jobs_threads" ] && [ "$jobs_limit" -gt 1 ]; then
  jobs_threads=$(( $(nproc) / jobs_limit ))
  [ "$jobs_threads" -ge 1 ] || jobs_threads=1
fi
jobs_failed=0
jobs_pids=()

# background runs ignore SIGINT (a non-interactive shell starts them so): pass a stop on as SIGTERM
_stop_jobs() {
  trap - INT TERM HUP
  if [ "${#jobs_pids[@]}" -gt 0 ]; then
    kill -TERM "${jobs_pids[@]}" 2>/dev/null || true
    wait "${jobs_pids[@]}" 2>/dev/null || true
  fi
  exit 143
}
trap _stop_jobs INT TERM HUP

# collects the status of every job that has ended (without waiting for a running one); a failure
# stops new starts
_reap_finished() {
  local running pid status left=()
  running=" $(jobs -rp | tr '\n' ' ') "
  for pid in "${jobs_pids[@]}"; do
    if [[ $running == *" $pid "* ]]; then left+=("$pid"); continue; fi
    status=0
    wait "$pid" || status=$?
    [ "$status" -eq 0 ] || jobs_failed=1
  done
  jobs_pids=("${left[@]}")
}

wait_for_slot() {
  _reap_finished
  while [ "${#jobs_pids[@]}" -ge "$jobs_limit" ]; do
    wait -n || true  # one job ended (its status is read by the reap below)
    _reap_finished
  done
  if [ "$jobs_failed" -ne 0 ]; then
    echo "a run of the batch failed: waiting for the others, starting no more" >&2
    finish_jobs
  fi
}

start_job() {
  if [ -n "$jobs_threads" ]; then
    # each variable a library reads for its thread pool: torch (OpenMP, MKL) and OpenBLAS
    set -- env OMP_NUM_THREADS="$jobs_threads" MKL_NUM_THREADS="$jobs_threads" \
      OPENBLAS_NUM_THREADS="$jobs_threads" "$@"
  fi
  if [ "$jobs_limit" -eq 1 ]; then
    # in the background all the same, waited for at once: bash runs a trap only once its foreground
    # command has ended, so a stop sent to the batch alone would leave a foreground run going
    local status=0
    "$@" &
    jobs_pids=("$!")
    wait "$!" || status=$?
    jobs_pids=()
    return "$status"  # a failed run stops the batch here (set -e)
  else
    wait_for_slot
    "$@" &
    jobs_pids+=("$!")
  fi
}

finish_jobs() {
  local pid status
  for pid in "${jobs_pids[@]}"; do
    status=0
    wait "$pid" || status=$?
    [ "$status" -eq 0 ] || jobs_failed=1
  done
  jobs_pids=()
  if [ "$jobs_failed" -ne 0 ]; then
    echo "a run of the batch failed (its message is above); rerun the batch to resume" >&2
    exit 1
  fi
}
