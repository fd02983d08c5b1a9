#!/usr/bin/env bash
# The paper's Table 6: the InfoQ allocation temperature tau, without the prompt module, synth-seq2.
# tau is chosen on a validation split of the training runs (never on the test runs): the sweep
# runs on that split; the best tau there is the one to use on the test protocol. All six runs
# share the first sweep run's plain first stage (base_model). Resumable run by run.
# The buffer between held-out and kept training submaps is the true-neighbour radius (25 m): the
# default (the negative radius, 50-60 m) keeps only 12-38% of the `small` scale's short routes,
# and on 23-76 training submaps InfoQ is 1.0 everywhere, so every tau gives the same run.
# Every seed gets its own run folders (tau-T-seedS).
#   bash experiments/tau_sweep.sh [OUT] [SEEDS]          (JOBS=N: N runs at once, experiments/jobs.sh)
set -euo pipefail
. "$(dirname "$0")/base_model.sh"
. "$(dirname "$0")/jobs.sh"
out=${1:-results/tau_sweep}
seeds=${2:-"0 1 2"}
lifelongpr generate --protocol synth-seq2 --scale small --seed 0 --out data/synth-seq2
lifelongpr validation-split --protocol data/synth-seq2/protocol.yaml --out data/synth-seq2-val --buffer 25
# tau by tau, 0.5 first: with JOBS > 1 every seed's base-training run starts before the runs that
# load its base
for tau in 0.5 1 2 4 8 16; do
  for seed in $seeds; do
    wait_for_slot
    shared=()
    [ "$tau" = 0.5 ] || shared_base "$out/tau-$tau-seed$seed" "$out/tau-0.5-seed$seed/stage_0.pt"
    start_job lifelongpr run --protocol data/synth-seq2-val/protocol.yaml --method lifelongpr --backbone minkloc3d \
      --config configs/experiments/small.yaml --seed "$seed" --quiet --out "$out/tau-$tau-seed$seed" \
      --set memory.tau=$tau --set method.prompt=false --set "name=tau-$tau" "${shared[@]}"
  done
done
finish_jobs
lifelongpr report "$out" --out "$out/report"
