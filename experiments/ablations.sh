#!/usr/bin/env bash
# The paper's Table 4 rows (a)-(f), Table 5's training strategies, and the replay-feature choice,
# on synth-seq2 (MinkLoc3D). Every row is a lifelongpr run from one plain first stage per seed
# (base_model: the head-to-head's stage_0.pt of that seed where this machine still has one, else
# the first row's), so the rows of a seed differ only in what happens from the second environment
# on. Row (f), the full method, which is also Table 5's two-stage row, has the head-to-head's
# lifelongpr configuration exactly, and is still run here from the rows' base: a first stage
# trained on another machine kind is another model (synth-seq2, seed 0: Oxford-like 87.7 where
# this batch's AVX2 base gives 82.3), and a row compared seed by seed must share its first stage.
# Every seed gets its own run folders (NAME-seedS), so the report pairs the rows seed by seed.
# Resumable run by run.
#   bash experiments/ablations.sh [OUT] [SEEDS]      (H2H: the head-to-head's folder, whose bases
#                                                    are offered; JOBS=N: N runs at once,
#                                                    experiments/jobs.sh)
set -euo pipefail
. "$(dirname "$0")/base_model.sh"
. "$(dirname "$0")/jobs.sh"
out=${1:-results/ablations}
seeds=${2:-"0 1 2"}
h2h=${H2H:-results/head_to_head}
lifelongpr generate --protocol synth-seq2 --scale small --seed 0 --out data/synth-seq2
# the --set overrides of a row
settings() {
  case $1 in
    # Table 4: select / forget / InfoQ / prompt
    a-random-random) echo "memory.select=random memory.forget=random memory.infoq=false method.prompt=false" ;;
    b-random-greedy) echo "memory.select=random memory.forget=greedy memory.infoq=false method.prompt=false" ;;
    c-greedy-random) echo "memory.select=greedy memory.forget=random memory.infoq=false method.prompt=false" ;;
    d-greedy-greedy) echo "memory.select=greedy memory.forget=greedy memory.infoq=false method.prompt=false" ;;
    e-greedy-infoq) echo "memory.select=greedy memory.forget=greedy memory.infoq=true method.prompt=false" ;;
    # Table 5: the other training strategies (with the full replay selection)
    # (f): the full method, the recipe as it stands (Table 5's two-stage row)
    f-full) ;;
    strategy-one-stage) echo "method.training_strategy=one-stage" ;;
    strategy-prompt-only) echo "method.training_strategy=prompt-only" ;;
    # the diversity score without its feature term (the spatial term of Eq. 7 alone)
    diversity-spatial) echo "memory.diversity=spatial" ;;
    *) echo "ablations.sh: unknown row $1" >&2; exit 2 ;;
  esac
}
# row by row, each over the seeds, row (a) first: with JOBS > 1 every seed's row (a) has started
# (it trains the seed's base where the head-to-head's is gone) before the rows that load it.
for row in a-random-random b-random-greedy c-greedy-random d-greedy-greedy e-greedy-infoq f-full \
           strategy-one-stage strategy-prompt-only diversity-spatial; do
  for seed in $seeds; do
    wait_for_slot
    run="$out/$row-seed$seed"
    bases=()
    needs_base "$run" && mapfile -t bases < <(row_bases "$out/a-random-random-seed$seed" "$run" "$h2h" synth-seq2 "$seed")
    shared_base "$run" "${bases[@]}"
    sets=(--set "name=$row")
    for s in $(settings "$row"); do sets+=(--set "$s"); done
    start_job lifelongpr run --protocol data/synth-seq2/protocol.yaml --method lifelongpr --backbone minkloc3d \
      --config configs/experiments/small.yaml --seed "$seed" --quiet --out "$run" \
      "${sets[@]}" "${shared[@]}"
  done
done
finish_jobs
lifelongpr report "$out" --out "$out/report"
