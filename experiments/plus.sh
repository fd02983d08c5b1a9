#!/usr/bin/env bash
# lifelongpr-plus against the faithful method, MinkLoc3D, synth-seq1 and synth-seq2, 5 seeds, and
# its parts one at a time (the ablation the variant is judged by). Every run starts from the
# head-to-head batch's plain first stage of its seed (ft-seedS/stage_0.pt, as lifelongpr there, or
# a sibling's where FT's is gone: experiments/base_model.sh),
# so the runs differ only from the second environment on and pair with the head-to-head's
# lifelongpr-seedS in one report; where none of those is on this machine, the later rows load the
# first row's (the same plain first stage, trained once). Resumable run by run.
#   bash experiments/plus.sh [OUT] [SEEDS] [PROTOCOLS] [ROWS]   (JOBS=N: N runs at once, jobs.sh)
set -euo pipefail
. "$(dirname "$0")/base_model.sh"
. "$(dirname "$0")/jobs.sh"
out=${1:-results/plus}
seeds=${2:-"0 1 2 3 4"}
protocols=${3:-"synth-seq1 synth-seq2"}
rows=${4:-"plus plus-float16 plus-teacher-prompt plus-pool pool-float32"}
h2h=${H2H:-results/head_to_head}
settings() {  # the --set overrides of a row, on top of the shipped lifelongpr-plus settings
  case $1 in
    plus) ;;                                                     # int8 replay: 3.99x the pairs
    plus-float16) echo "method.replay_storage=float16" ;;        # 2x the pairs
    plus-float32) echo "method.replay_storage=float32" ;;        # the faithful memory (a check)
    plus-teacher-prompt) echo "method.teacher_prompt=true" ;;
    # a prompt module per environment, routed by keys, the teacher with each sample's own prompt
    plus-pool) echo "method.prompt_pool=true method.teacher_prompt=true" ;;
    # the pool alone, on the faithful float32 memory: what the pool does without the extra pairs
    pool-float32) echo "method.replay_storage=float32 method.prompt_pool=true method.teacher_prompt=true" ;;
    plus-infonce-*) echo "method.infonce_weight=${1#plus-infonce-}" ;;  # W from infonce_sweep.sh
    *) echo "plus.sh: unknown row $1" >&2; exit 2 ;;
  esac
}
for row in $rows; do settings "$row" > /dev/null; done  # an unknown row stops the batch before any run
read -r first_row _ <<< "$rows"
for protocol in $protocols; do
  lifelongpr generate --protocol "$protocol" --scale small --seed 0 --out "data/$protocol"
done
for protocol in $protocols; do
  # row by row, each over the seeds: with JOBS > 1 every seed's first row has started (it trains
  # the seed's base where the head-to-head's is gone) before the rows that load it
  for row in $rows; do
    for seed in $seeds; do
      sets=(--set "name=$row")
      for s in $(settings "$row"); do sets+=(--set "$s"); done
      wait_for_slot
      bases=()
      if needs_base "$out/$protocol/$row-seed$seed"; then
        mapfile -t bases < <(plain_bases "$h2h/$protocol" "$seed"; other_bases "$h2h" "$protocol" "$seed")
        bases+=("$out/$protocol/$first_row-seed$seed/stage_0.pt")
      fi
      shared_base "$out/$protocol/$row-seed$seed" "${bases[@]}"
      start_job lifelongpr run --protocol "data/$protocol/protocol.yaml" --method lifelongpr-plus --backbone minkloc3d \
        --config configs/experiments/small.yaml --seed "$seed" --quiet \
        --out "$out/$protocol/$row-seed$seed" "${sets[@]}" "${shared[@]}"
    done
  done
done
finish_jobs
for protocol in $protocols; do
  # with the faithful method's runs of the same seeds, so that summary.json pairs them
  lifelongpr report "$out/$protocol" "$h2h/$protocol" --out "$out/$protocol/report"
done
