# Sourced by the batch scripts: the runs of a batch share one plain first stage (a base model),
# another run's stage_0.pt. The committed results of a finished batch hold no checkpoints, so on
# a new machine the base of a run still to do may be missing; that run then trains its first
# stage itself, which gives the same model (same seed and settings, deterministic on CPU). A run
# already started keeps what its config.json recorded, so that resuming it never counts as
# another configuration.
#   shared_base RUN_DIR BASE   sets the array `shared` to the --set arguments for RUN_DIR
shared_base() {
  local run=$1 base=$2 recorded
  shared=()
  if [ -f "$run/config.json" ]; then
    recorded=$(python -c 'import json, sys; print((json.load(open(sys.argv[1])).get("config") or {}).get("base_model") or "")' "$run/config.json")
    if [ -n "$recorded" ]; then shared=(--set "base_model=$recorded"); fi
  elif [ -f "$base" ]; then
    shared=(--set "base_model=$base")
  fi
}
