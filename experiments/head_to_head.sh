#!/usr/bin/env bash
# Head-to-head: ft / incloud / ccl / lifelongpr / joint on MinkLoc3D, synth-seq1 and synth-seq2,
# 3 seeds (30 runs), then one report per protocol. Resumable run by run: rerun the script to
# continue (finished run directories are skipped, unfinished ones resumed).
#   bash experiments/head_to_head.sh [OUT] [SEEDS]
set -euo pipefail
out=${1:-results/head_to_head}
seeds=${2:-"0 1 2"}
for protocol in synth-seq1 synth-seq2; do
  lifelongpr generate --protocol "$protocol" --scale small --seed 0 --out "data/$protocol"
  for seed in $seeds; do
    for method in ft incloud ccl lifelongpr joint; do
      lifelongpr run --protocol "data/$protocol/protocol.yaml" --method "$method" --backbone minkloc3d \
        --config configs/experiments/small.yaml --seed "$seed" --quiet \
        --out "$out/$protocol/$method-seed$seed"
    done
  done
  lifelongpr report "$out/$protocol" --out "$out/$protocol/report"
done
