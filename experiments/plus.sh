#!/usr/bin/env bash
# lifelongpr-plus against the faithful method, MinkLoc3D, synth-seq1 and synth-seq2, 5 seeds (the
# default rows), and its parts one at a time (the ablation, 3 seeds on synth-seq2: each row is the
# shipped variant less one part, rows of experiments/plus_rows.sh):
#   bash experiments/plus.sh results/plus "0 1 2" synth-seq2 \
#     "lifelongpr plus-float32+plus-b32+plus-infonce-0.3 plus-infonce-0.3 plus-b32"
# (float32 replay, the faithful memory; batches of 8 later, the setting's; no InfoNCE). The rows
# of a seed share one plain first stage (experiments/base_model.sh, row_bases: the head-to-head's
# of that seed where this machine still has it, else the one the first row trains), so they differ
# only from the second environment on; the first row, `lifelongpr`, is the faithful method itself,
# run here from that stage rather than taken from the head-to-head, whose first stages were
# trained on other machine kinds (other models). The report pairs every row with it and with the
# head-to-head's baselines (their first stages may differ: the report names those seeds).
# Resumable run by run.
#   bash experiments/plus.sh [OUT] [SEEDS] [PROTOCOLS] [ROWS]   (JOBS=N: N runs at once, jobs.sh)
set -euo pipefail
. "$(dirname "$0")/base_model.sh"
. "$(dirname "$0")/jobs.sh"
. "$(dirname "$0")/plus_rows.sh"
out=${1:-results/plus}
seeds=${2:-"0 1 2 3 4"}
protocols=${3:-"synth-seq1 synth-seq2"}
rows=${4:-"lifelongpr lifelongpr-plus"}
h2h=${H2H:-results/head_to_head}
plus_check_rows "$rows"
read -r first_row _ <<< "$rows"
for protocol in $protocols; do
  lifelongpr generate --protocol "$protocol" --scale small --seed 0 --out "data/$protocol"
done
for protocol in $protocols; do
  # row by row, each over the seeds: with JOBS > 1 every seed's first row has started (it trains
  # the seed's base where the head-to-head's is gone) before the rows that load it
  for row in $rows; do
    method=$(plus_row_method "$row")
    for seed in $seeds; do
      run="$out/$protocol/$row-seed$seed"
      sets=(--set "name=$row")
      for s in $(plus_row_settings "$row"); do sets+=(--set "$s"); done
      wait_for_slot
      bases=()
      needs_base "$run" && mapfile -t bases < <(row_bases "$out/$protocol/$first_row-seed$seed" "$run" "$h2h" "$protocol" "$seed")
      shared_base "$run" "${bases[@]}"
      start_job lifelongpr run --protocol "data/$protocol/protocol.yaml" --method "$method" --backbone minkloc3d \
        --config configs/experiments/small.yaml --seed "$seed" --quiet \
        --out "$run" "${sets[@]}" "${shared[@]}"
    done
  done
done
finish_jobs
# the faithful method's runs of the head-to-head join the report only when this batch ran none of
# its own (the same label and seed twice would be an error)
h2h_methods="ft incloud joint ccl"
[[ " $rows " == *" lifelongpr "* ]] || h2h_methods+=" lifelongpr"
for protocol in $protocols; do
  baselines=()
  for method in $h2h_methods; do
    for run in "$h2h/$protocol/$method"-seed*; do [ -d "$run" ] && baselines+=("$run"); done
  done
  lifelongpr report "$out/$protocol" "${baselines[@]}" --out "$out/$protocol/report"
done
