#!/usr/bin/env bash
# lifelongpr-plus's InfoNCE weight, chosen on a validation split of synth-seq2's training runs
# (never on the test runs), as tau is (experiments/tau_sweep.sh, whose split and buffer this
# reuses): weight 0 is the variant without the term. Every run of a seed shares the first run's
# plain first stage (base_model). The weight that is best here is the one experiments/plus.sh
# then measures on the test protocols (its row plus-infonce-W). Resumable run by run.
#   bash experiments/infonce_sweep.sh [OUT] [SEEDS] [WEIGHTS]   (JOBS=N: N runs at once, jobs.sh)
set -euo pipefail
. "$(dirname "$0")/base_model.sh"
. "$(dirname "$0")/jobs.sh"
out=${1:-results/infonce_sweep}
seeds=${2:-"0 1 2"}
weights=${3:-"0 0.1 0.3 1"}
lifelongpr generate --protocol synth-seq2 --scale small --seed 0 --out data/synth-seq2
lifelongpr validation-split --protocol data/synth-seq2/protocol.yaml --out data/synth-seq2-val --buffer 25
read -r first_weight _ <<< "$weights"
# weight by weight, the first one first: with JOBS > 1 every seed's base-training run starts
# before the runs that load its base
for weight in $weights; do
  for seed in $seeds; do
    wait_for_slot
    shared=()
    if [ "$weight" != "$first_weight" ]; then
      shared_base "$out/infonce-$weight-seed$seed" "$out/infonce-$first_weight-seed$seed/stage_0.pt"
    fi
    start_job lifelongpr run --protocol data/synth-seq2-val/protocol.yaml --method lifelongpr-plus --backbone minkloc3d \
      --config configs/experiments/small.yaml --seed "$seed" --quiet --out "$out/infonce-$weight-seed$seed" \
      --set method.infonce_weight="$weight" --set "name=infonce-$weight" "${shared[@]}"
  done
done
finish_jobs
lifelongpr report "$out" --out "$out/report"
