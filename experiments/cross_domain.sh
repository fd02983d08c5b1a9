#!/usr/bin/env bash
# Domain shift on shared places (docs/results.md, "Domain shift on shared places"): every
# synthetic world's test region, queries re-recorded with every domain's sensor and recipe;
# first with the bird's-eye histogram, then with the MinkLoc3D models of
# experiments/domain_shift.sh (run that first).
#   bash experiments/cross_domain.sh [OUT] [MODELS]
set -euo pipefail
out=${1:-results/cross_domain}
models=${2:-results/domain_shift/synth-seq1}
all="oxford-like dcc-like riverside-like inhouse-like hankou-like campus-like"
mkdir -p "$out"
lifelongpr cross-domain $(for w in $all; do echo --world "$w"; done) --recipes $all --out "$out/bev.json"
for env in oxford dcc riverside inhouse; do
  lifelongpr cross-domain --world "$env-like" --recipes $all --ckpt "$models/$env/model.pt" \
    --out "$out/minkloc3d-$env.json"
done
