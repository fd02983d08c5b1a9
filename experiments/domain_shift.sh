#!/usr/bin/env bash
# Domain shift of the synthetic benchmark, measured with the learned model: MinkLoc3D trained from
# scratch on each environment of a protocol (the `small` budget's first stage: 10 epochs), then
# every model evaluated on every environment (`lifelongpr transfer`). Each column compares an
# environment's own model with the models trained elsewhere. Resumable model by model.
#   bash experiments/domain_shift.sh [PROTOCOL] [OUT] [SEED]
set -euo pipefail
protocol=${1:-synth-seq1}
out=${2:-results/domain_shift/$protocol}
seed=${3:-0}
lifelongpr generate --protocol "$protocol" --scale small --seed 0 --out "data/$protocol"
envs=$(python -c "import yaml,sys; print(' '.join(e['name'] for e in yaml.safe_load(open(sys.argv[1]))['environments']))" "data/$protocol/protocol.yaml")
ckpts=()
for env in $envs; do
  lifelongpr train --protocol "data/$protocol/protocol.yaml" --env "$env" --backbone minkloc3d \
    --config configs/experiments/small.yaml --seed "$seed" --quiet --out "$out/$env"
  ckpts+=(--ckpt "$out/$env/model.pt")
done
lifelongpr transfer "${ckpts[@]}" --protocol "data/$protocol/protocol.yaml" --quiet --out "$out/transfer.json"
