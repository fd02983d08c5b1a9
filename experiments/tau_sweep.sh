#!/usr/bin/env bash
# The paper's Table 6: the InfoQ allocation temperature tau, without the prompt module, synth-seq2.
# tau is chosen on a validation split of the training runs (never on the test runs): the sweep
# runs on that split; the best tau there is the one to use on the test protocol.
#   bash experiments/tau_sweep.sh [OUT] [SEED]
set -euo pipefail
out=${1:-results/tau_sweep}
seed=${2:-0}
lifelongpr generate --protocol synth-seq2 --scale small --seed 0 --out data/synth-seq2
lifelongpr validation-split --protocol data/synth-seq2/protocol.yaml --out data/synth-seq2-val
for tau in 0.5 1 2 4 8 16; do
  lifelongpr run --protocol data/synth-seq2-val/protocol.yaml --method lifelongpr --backbone minkloc3d \
    --config configs/experiments/small.yaml --seed "$seed" --quiet --out "$out/tau-$tau" \
    --set memory.tau=$tau --set method.prompt=false --set "name=tau-$tau"
done
lifelongpr report "$out" --out "$out/report"
