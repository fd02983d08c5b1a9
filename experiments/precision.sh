#!/usr/bin/env bash
# bf16 against fp32: each backbone trained on the Oxford-like environment of synth-seq1 (`small`,
# the budget's first stage: 10 epochs) once per precision, same seed; then a table of Recall@1 and
# training / evaluation seconds (bf16 needs a CPU with AMX or AVX512-BF16 to be fast). Resumable
# run by run: finished run directories are skipped.
#   bash experiments/precision.sh [OUT] [SEED] [BACKBONES]
set -euo pipefail
out=${1:-results/precision}
seed=${2:-0}
backbones=${3:-"minkloc3d pointnetvlad patchaugnet"}
protocol=synth-seq1
lifelongpr generate --protocol "$protocol" --scale small --seed 0 --out "data/$protocol"
for backbone in $backbones; do
  for precision in fp32 bf16; do
    lifelongpr train --protocol "data/$protocol/protocol.yaml" --env oxford --backbone "$backbone" \
      --config configs/experiments/small.yaml --seed "$seed" --precision "$precision" --quiet \
      --out "$out/$backbone-$precision-seed$seed"
  done
done
python - "$out" "$seed" $backbones <<'EOF'
import json
import sys
from pathlib import Path

out, seed, backbones = Path(sys.argv[1]), sys.argv[2], sys.argv[3:]
rows = []
print("| backbone | precision | Recall@1 | train s | eval s |")
print("|---|---|---|---|---|")
for backbone in backbones:
    for precision in ("fp32", "bf16"):
        results = json.loads((out / f"{backbone}-{precision}-seed{seed}" / "results.json").read_text())
        stage = results["stages"][-1]
        row = {"backbone": backbone, "precision": results["precision"],
               "recall@1": round(stage["recall@1"]["oxford"], 2),
               "train_seconds": round(stage["train_seconds"], 1), "eval_seconds": round(stage["eval_seconds"], 1)}
        rows.append(row)
        print(f"| {backbone} | {row['precision']} | {row['recall@1']} | {row['train_seconds']} | {row['eval_seconds']} |")
(out / f"precision-seed{seed}.json").write_text(json.dumps(rows, indent=1) + "\n")
EOF
