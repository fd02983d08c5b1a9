#!/usr/bin/env bash
# lifelongpr-plus's parts and its InfoNCE weight chosen on a validation split of synth-seq2's
# training runs (never on the test runs), as tau is (experiments/tau_sweep.sh, whose split and
# buffer this reuses). The rows are plus.sh's (experiments/plus_rows.sh); the first, `lifelongpr`,
# is the faithful method, which every other row of a seed is paired with: they all start from its
# plain first stage (base_model), so they differ only from the second environment on. The parts
# and the weight that help here are the ones the variant keeps for plus.sh's test runs.
# Resumable run by run; a seed list of "0" first gives one run of every row early, and the same
# command with "0 1 2" later adds the other seeds (finished runs are skipped).
#   bash experiments/plus_validation.sh [OUT] [SEEDS] [ROWS]   (JOBS=N: N runs at once, jobs.sh)
set -euo pipefail
. "$(dirname "$0")/base_model.sh"
. "$(dirname "$0")/jobs.sh"
. "$(dirname "$0")/plus_rows.sh"
out=${1:-results/plus_validation}
seeds=${2:-"0 1 2"}
rows=${3:-"lifelongpr plus plus-b32 plus-pool plus-infonce-0.1 plus-infonce-0.3 plus-infonce-1"}
plus_check_rows "$rows"
read -r first_row _ <<< "$rows"
lifelongpr generate --protocol synth-seq2 --scale small --seed 0 --out data/synth-seq2
lifelongpr validation-split --protocol data/synth-seq2/protocol.yaml --out data/synth-seq2-val --buffer 25
# row by row, each over the seeds: with JOBS > 1 every seed's first row (which trains the seed's
# base: the split's first environment is no test protocol's, so no other batch has it) starts
# before the rows that load it
for row in $rows; do
  method=$(plus_row_method "$row")
  for seed in $seeds; do
    run="$out/$row-seed$seed"
    sets=(--set "name=$row")
    for s in $(plus_row_settings "$row"); do sets+=(--set "$s"); done
    wait_for_slot
    bases=()
    if [ "$row" != "$first_row" ] && needs_base "$run"; then
      mapfile -t bases < <(row_bases "$out/$first_row-seed$seed" "$run" "" synth-seq2-val "$seed")
    fi
    shared_base "$run" "${bases[@]}"
    start_job lifelongpr run --protocol data/synth-seq2-val/protocol.yaml --method "$method" --backbone minkloc3d \
      --config configs/experiments/small.yaml --seed "$seed" --quiet --out "$run" "${sets[@]}" "${shared[@]}"
  done
done
finish_jobs
lifelongpr report "$out" --out "$out/report"
