# Sourced by the batch scripts: the runs of a batch share one plain first stage (a base model),
# another run's stage_0.pt. The committed results of a finished batch hold no checkpoints, so on
# a new machine the base of a run still to do may be missing; shared_base then takes the next
# candidate that exists (a sibling run of the same seed that trained, or loaded, the same plain
# first stage), and with none, the run trains its first stage itself, which gives the same model
# (same seed and settings, deterministic on CPU; the runner refuses a base trained otherwise). A
# run already started keeps what its config.json recorded, so that resuming it never counts as
# another configuration. (bash 4.4 or later: mapfile, and empty arrays under `set -u`.)
#   shared_base RUN_DIR BASE [BASE ...]   sets the array `shared` to the --set arguments for RUN_DIR
shared_base() {
  local run=$1 recorded base
  shift
  shared=()
  if [ -f "$run/config.json" ]; then
    recorded=$(recorded_base "$run")
    if [ -n "$recorded" ]; then shared=(--set "base_model=$recorded"); fi
    return 0
  fi
  for base in "$@"; do
    if [ -f "$base" ]; then shared=(--set "base_model=$base"); return 0; fi
  done
}
# The base model a started run recorded in its config.json (empty when it trained its own first
# stage or has not started).
#   recorded_base RUN_DIR   prints the path
recorded_base() {
  [ -f "$1/config.json" ] || return 0
  python -c 'import json, sys; print((json.load(open(sys.argv[1])).get("config") or {}).get("base_model") or "")' "$1/config.json"
}
# True when RUN_DIR has not started (no config.json): only then is its base chosen, so that a batch
# looks for candidates (other_bases loads each file it offers) for the runs still to start, not
# for every finished or resumed run it passes.
#   needs_base RUN_DIR
needs_base() {
  [ ! -f "$1/config.json" ]
}
# The stage_0.pt of the head-to-head runs of one seed whose first stage is plain training, FT's
# first (it trains the base the others load).
#   plain_bases DIR SEED   prints the candidate paths, one a line
plain_bases() {
  local method
  for method in ft incloud joint lifelongpr; do echo "$1/$method-seed$2/stage_0.pt"; done
}
# The same from the batch's other sequences: synth-seq1 and synth-seq2 begin with the same
# Oxford-like data, so a seed's plain first stage is the same model in both. Only a model file
# that records the digest of its data is offered (the runner checks it against this run's; an
# older file without one would be refused).
#   other_bases OUT PROTOCOL SEED   prints the paths, one a line
other_bases() {
  local protocol base
  for protocol in synth-seq1 synth-seq2; do
    [ "$protocol" = "$2" ] && continue
    for base in $(plain_bases "$1/$protocol" "$3"); do
      if [ -f "$base" ] && python -c 'import sys, torch; state = torch.load(sys.argv[1], map_location="cpu", weights_only=True); sys.exit(0 if isinstance(state.get("data"), dict) else 1)' "$base" 2>/dev/null; then
        echo "$base"
      fi
    done
  done
}
# The base candidates of a run in a batch whose rows of a seed all share one first stage (the
# ablations, plus.sh): the seed's first row looks for a plain first stage this machine already
# has (the head-to-head's of its seed, then the other sequence's; with none it trains its own);
# every later row takes the first row's (the base it recorded, else its own stage_0.pt, the same
# model), and where neither file is left (the first row finished on another disk: committed runs
# keep no checkpoint), the stage_0.pt of another row of the seed in the same folder, so that the
# rows still to run on a new machine share the first stage the first of them trains instead of
# each training its own. Never a head-to-head base found later: one trained on another machine
# kind is another model, and it would split the seed's rows across two first stages.
#   row_bases FIRST_RUN RUN H2H_DIR PROTOCOL SEED   prints the candidate paths, one a line
row_bases() {
  local sibling
  if [ "$2" = "$1" ]; then
    plain_bases "$3/$4" "$5"
    other_bases "$3" "$4" "$5"
  else
    recorded_base "$1"
    echo "$1/stage_0.pt"
    for sibling in "$(dirname "$1")"/*-seed"$5"/stage_0.pt; do
      [ "$(dirname "$sibling")" = "$2" ] || [ ! -f "$sibling" ] || echo "$sibling"
    done
  fi
}
