#!/usr/bin/env bash
# The paper's Table 4 rows (a)-(f), Table 5's training strategies, and the replay-feature choice,
# on synth-seq2 (MinkLoc3D). Every row is a lifelongpr run with the same plain first stage as the
# head-to-head's runs of its seed, so every row starts from that stage_0.pt (base_model: the
# head-to-head's, or with none on this machine the first row's); the runs differ only in what
# happens from the second environment on. Row (f), the full method, which is also Table 5's
# two-stage row, has the head-to-head's lifelongpr configuration exactly: it is that run
# (lifelongpr-seedS there, run here when missing, in the head-to-head's form), not a second copy,
# and the report takes it from there. Every seed gets its own run folders (NAME-seedS), so the
# report pairs the rows seed by seed. Resumable run by run. Row (f) writes into the head-to-head's
# folder: run the two batches one after the other, not at once (a run directory is locked by the
# process running it, and the second process would stop the batch there).
#   bash experiments/ablations.sh [OUT] [SEEDS]      (H2H: the head-to-head's folder)
set -euo pipefail
. "$(dirname "$0")/base_model.sh"
out=${1:-results/ablations}
seeds=${2:-"0 1 2"}
h2h=${H2H:-results/head_to_head}
lifelongpr generate --protocol synth-seq2 --scale small --seed 0 --out data/synth-seq2
run() {  # name, then --set overrides
  local name=$1; shift
  local sets=()
  for s in "$@"; do sets+=(--set "$s"); done
  shared_base "$out/$name-seed$seed" "${bases[@]}"
  sets+=("${shared[@]}")
  lifelongpr run --protocol data/synth-seq2/protocol.yaml --method lifelongpr --backbone minkloc3d \
    --config configs/experiments/small.yaml --seed "$seed" --quiet --out "$out/$name-seed$seed" \
    --set "name=$name" "${sets[@]}"
}
for seed in $seeds; do
mapfile -t bases < <(plain_bases "$h2h/synth-seq2" "$seed"; other_bases "$h2h" synth-seq2 "$seed")
bases+=("$out/a-random-random-seed$seed/stage_0.pt")
# Table 4: select / forget / InfoQ / prompt
run a-random-random        memory.select=random memory.forget=random memory.infoq=false method.prompt=false
run b-random-greedy        memory.select=random memory.forget=greedy memory.infoq=false method.prompt=false
run c-greedy-random        memory.select=greedy memory.forget=random memory.infoq=false method.prompt=false
run d-greedy-greedy        memory.select=greedy memory.forget=greedy memory.infoq=false method.prompt=false
run e-greedy-infoq         memory.select=greedy memory.forget=greedy memory.infoq=true  method.prompt=false
# row (f): the full method, two-stage training (Table 5's two-stage row): the head-to-head's run
shared_base "$h2h/synth-seq2/lifelongpr-seed$seed" "${bases[@]}"
lifelongpr run --protocol data/synth-seq2/protocol.yaml --method lifelongpr --backbone minkloc3d \
  --config configs/experiments/small.yaml --seed "$seed" --quiet \
  --out "$h2h/synth-seq2/lifelongpr-seed$seed" "${shared[@]}"
# Table 5: the other training strategies (with the full replay selection)
run strategy-one-stage     method.training_strategy=one-stage
run strategy-prompt-only   method.training_strategy=prompt-only
# the diversity score without its feature term (the spatial term of Eq. 7 alone)
run diversity-spatial      memory.diversity=spatial
done
full=()
for seed in $seeds; do full+=("$h2h/synth-seq2/lifelongpr-seed$seed"); done
lifelongpr report "$out" "${full[@]}" --out "$out/report"
