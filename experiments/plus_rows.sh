# Sourced by the lifelongpr-plus batches (plus.sh on the test protocols, plus_validation.sh on the
# validation split): the rows they know, so that a row means the same run in both, and the same
# run before and after the screen chose what lifelongpr-plus ships.
#   plus_row_settings ROW   prints the row's --set overrides, one a word: nothing for the two
#                           methods as they ship (`lifelongpr`, `lifelongpr-plus`); for a row of
#                           the screen, its base (below) and then the row's part, or every part of
#                           a row joined by "+" (plus-b32+plus-infonce-0.3); exit 2 for an unknown row
#   plus_row_method ROW     prints the method the row runs
#   plus_check_rows ROWS    stops the batch (exit 2) at an unknown row, before any run
# The screen's base: lifelongpr-plus as the screen began, int8 replay and every other setting the
# faithful method's. The screen's rows are written on it rather than on the shipped settings, which
# the screen itself chose: written on those, its finished rows would name other runs afterwards.
PLUS_SCREEN_BASE="method.replay_storage=int8 method.later_batch_size=0 method.infonce_weight=0.0"
plus_row_settings() {
  case $1 in
    lifelongpr|lifelongpr-plus) return 0 ;;  # the faithful method, and the variant as it ships
  esac
  local parts
  parts=$(plus_row_parts "$1") || return 2
  echo "$PLUS_SCREEN_BASE" $parts
}
# The overrides of a screen row's parts, on top of the screen's base.
plus_row_parts() {
  local part
  if [[ $1 == *+* ]]; then  # a combination of the screen's rows (never a method's own row)
    for part in ${1//+/ }; do
      case $part in
        lifelongpr) echo "plus rows: $1 combines the faithful row" >&2; return 2 ;;
        lifelongpr-plus) echo "plus rows: $1 combines the shipped variant's row" >&2; return 2 ;;
      esac
      plus_row_parts "$part" || return 2
    done
    return 0
  fi
  case $1 in
    plus) ;;                                                     # int8 replay: 3.75x the pairs (120 for 32)
    plus-float16) echo "method.replay_storage=float16" ;;        # 1.94x the pairs (62 for 32)
    plus-float32) echo "method.replay_storage=float32" ;;        # the faithful memory (a check)
    plus-teacher-prompt) echo "method.teacher_prompt=true" ;;
    # a prompt module per environment, routed by keys, the teacher with each sample's own prompt
    plus-pool) echo "method.prompt_pool=true method.teacher_prompt=true" ;;
    # the pool alone, on the faithful float32 memory (less its keys' bytes: 31 pairs for 32): what
    # the pool does without the extra pairs
    pool-float32) echo "method.replay_storage=float32 method.prompt_pool=true method.teacher_prompt=true" ;;
    # the stored pairs the model forgets most, not the most diverse ones, when a share shrinks
    plus-forgetting) echo "memory.forget=forgetting" ;;
    # batches of 32 clouds from the second stage on (16 pairs, 8 of them replayed), CCL's batch
    plus-b32) echo "method.later_batch_size=32" ;;
    plus-infonce-*) echo "method.infonce_weight=${1#plus-infonce-}" ;;  # weight W, chosen on the validation split
    # the backbone phase's learning rate R (the paper's 2e-4): how far a new domain is learned in
    # the backbone's 6 epochs, at the faithful method's compute
    plus-blr-*) echo "method.backbone_lr=${1#plus-blr-}" ;;
    # prompt and backbone trained together for the two phases' 80 epochs (one phase, each at its
    # two-stage rate): the same epochs x samples, but the backbone learns through all of them; on
    # MinkLoc3D the frozen-backbone prompt phase moves the descriptors little (Table 5's reading)
    plus-one-stage) echo "method.training_strategy=one-stage method.epochs=80" ;;
    *) echo "plus rows: unknown row $1" >&2; return 2 ;;
  esac
}
plus_row_method() {
  if [ "$1" = lifelongpr ]; then echo lifelongpr; else echo lifelongpr-plus; fi
}
plus_check_rows() {
  local row
  for row in $1; do plus_row_settings "$row" > /dev/null || exit 2; done
}
