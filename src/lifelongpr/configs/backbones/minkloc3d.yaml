# MinkLoc3D v1 (1.06 M parameters) on the pure-torch sparse convolution (backend: torch | spconv | minkowski).
# Precision stays fp32 (the run default): bf16 gains nothing on its memory-bound gather / scatter
# (experiments/precision.sh: 46.8 s against 42.3 s for 10 epochs, the same Recall@1 83.7).
model:
  backbone: minkloc3d
  params:
    backend: torch
