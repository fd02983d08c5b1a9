#!/usr/bin/env bash
# The paper's Table 4 rows (a)-(f) and Table 5's training strategies, on synth-seq2 (MinkLoc3D).
#   bash experiments/ablations.sh [OUT] [SEED]
set -euo pipefail
out=${1:-results/ablations}
seed=${2:-0}
lifelongpr generate --protocol synth-seq2 --scale small --seed 0 --out data/synth-seq2
run() {  # name, then --set overrides
  local name=$1; shift
  local sets=()
  for s in "$@"; do sets+=(--set "$s"); done
  lifelongpr run --protocol data/synth-seq2/protocol.yaml --method lifelongpr --backbone minkloc3d \
    --config configs/experiments/small.yaml --seed "$seed" --quiet --out "$out/$name" --set "name=$name" "${sets[@]}"
}
# Table 4: select / forget / InfoQ / prompt
run a-random-random        memory.select=random memory.forget=random memory.infoq=false method.prompt=false
run b-random-greedy        memory.select=random memory.forget=greedy memory.infoq=false method.prompt=false
run c-greedy-random        memory.select=greedy memory.forget=random memory.infoq=false method.prompt=false
run d-greedy-greedy        memory.select=greedy memory.forget=greedy memory.infoq=false method.prompt=false
run e-greedy-infoq         memory.select=greedy memory.forget=greedy memory.infoq=true  method.prompt=false
run f-greedy-infoq-prompt  memory.select=greedy memory.forget=greedy memory.infoq=true  method.prompt=true
# Table 5: training strategies (with the full replay selection)
run strategy-one-stage     method.training_strategy=one-stage
run strategy-prompt-only   method.training_strategy=prompt-only
run strategy-two-stage     method.training_strategy=two-stage
lifelongpr report "$out" --out "$out/report"
