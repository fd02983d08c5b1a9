#!/usr/bin/env bash
# Head-to-head: ft / incloud / ccl / lifelongpr / joint on MinkLoc3D, synth-seq1 and synth-seq2,
# 5 seeds (50 runs), then one report per protocol. Resumable run by run: rerun the script to
# continue (finished run directories are skipped, unfinished ones resumed).
#   bash experiments/head_to_head.sh [OUT] [SEEDS] [PROTOCOLS] [METHODS]
# METHODS "ft joint" judges a benchmark setting by FT's forgetting and Joint's bound alone, as a
# setting must be chosen without looking at the methods it is meant to compare.
# JOBS=N runs N at once (experiments/jobs.sh).
set -euo pipefail
. "$(dirname "$0")/base_model.sh"
. "$(dirname "$0")/jobs.sh"
out=${1:-results/head_to_head}
seeds=${2:-"0 1 2 3 4"}
protocols=${3:-"synth-seq1 synth-seq2"}
methods=${4:-"ft incloud joint ccl lifelongpr"}
for protocol in $protocols; do
  lifelongpr generate --protocol "$protocol" --scale small --seed 0 --out "data/$protocol"
done
for protocol in $protocols; do
  # method by method, FT first: ft trains the base model (first stage) that incloud, joint and
  # lifelongpr start from, as the paper starts every method from one backbone trained on the
  # first environment, so with JOBS > 1 every seed's FT has started before the runs that load its
  # base; ccl trains its first stage with its own contrastive objective
  for method in $methods; do
    for seed in $seeds; do
      wait_for_slot
      label=$method
      shared=() settings=()
      case $method in
        # CCL's later stages at its release's own rate (its first stage keeps the setting's rate): its
        # loss turned non-finite at train.lr_scale 10 (synth-seq1 seed 1, in its second stage) and
        # at 3 (the same seed, in its third), and the rule fixed before its runs steps a diverging
        # method down 10 -> 3 -> 1, for every seed alike, named in its label (docs/results.md).
        # In its release's batches of 32 clouds, every stage: the setting's 8 leave its BatchNorm
        # layers 4 new clouds (2 pairs) a batch in the later stages, and one seed's second stage
        # learned 20 points less on both domains than in batches of 32 (docs/results.md)
        ccl) label=ccl-lr1-b32
             settings=(--set train.lr_scale=1 --set train.batch_size=32 --set train.batch_size_limit=32
                       --set name=$label) ;;
      esac
      run="$out/$protocol/$label-seed$seed"
      case $method in
        incloud|joint|lifelongpr)
          bases=()
          needs_base "$run" && mapfile -t bases < <(plain_bases "$out/$protocol" "$seed"; other_bases "$out" "$protocol" "$seed")
          shared_base "$run" "${bases[@]}" ;;
      esac
      start_job lifelongpr run --protocol "data/$protocol/protocol.yaml" --method "$method" --backbone minkloc3d \
        --config configs/experiments/small.yaml --seed "$seed" --quiet \
        --out "$run" "${shared[@]}" "${settings[@]}"
    done
  done
done
finish_jobs
for protocol in $protocols; do
  lifelongpr report "$out/$protocol" --out "$out/$protocol/report"
done
