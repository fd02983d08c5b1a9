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
#   bash experiments/ablations.sh [OUT] [SEEDS]      (H2H: the head-to-head's folder; JOBS=N: N
#                                                    runs at once, experiments/jobs.sh)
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
    strategy-one-stage) echo "method.training_strategy=one-stage" ;;
    strategy-prompt-only) echo "method.training_strategy=prompt-only" ;;
    # the diversity score without its feature term (the spatial term of Eq. 7 alone)
    diversity-spatial) echo "memory.diversity=spatial" ;;
    *) echo "ablations.sh: unknown row $1" >&2; exit 2 ;;
  esac
}
# row by row, each over the seeds, row (a) first: with JOBS > 1 every seed's row (a) has started
# (it trains the seed's base where the head-to-head's is gone) before the rows that load it.
# Row f-full is the head-to-head's lifelongpr run.
for row in a-random-random b-random-greedy c-greedy-random d-greedy-greedy e-greedy-infoq f-full \
           strategy-one-stage strategy-prompt-only diversity-spatial; do
  for seed in $seeds; do
    wait_for_slot
    if [ "$row" = f-full ]; then run="$h2h/synth-seq2/lifelongpr-seed$seed"; else run="$out/$row-seed$seed"; fi
    bases=()
    if needs_base "$run"; then
      mapfile -t bases < <(plain_bases "$h2h/synth-seq2" "$seed"; other_bases "$h2h" synth-seq2 "$seed")
      bases+=("$out/a-random-random-seed$seed/stage_0.pt")
    fi
    shared_base "$run" "${bases[@]}"
    sets=()
    if [ "$row" != f-full ]; then
      sets=(--set "name=$row")
      for s in $(settings "$row"); do sets+=(--set "$s"); done
    fi
    start_job lifelongpr run --protocol data/synth-seq2/protocol.yaml --method lifelongpr --backbone minkloc3d \
      --config configs/experiments/small.yaml --seed "$seed" --quiet --out "$run" \
      "${sets[@]}" "${shared[@]}"
  done
done
finish_jobs
full=()
for seed in $seeds; do full+=("$h2h/synth-seq2/lifelongpr-seed$seed"); done
lifelongpr report "$out" "${full[@]}" --out "$out/report"
