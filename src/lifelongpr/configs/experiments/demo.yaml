# `lifelongpr demo`: synth-seq1 end to end on MinkLoc3D in under 10 minutes on 2 CPU cores.
# Sizes are tuned so that fine-tuning visibly forgets (F clearly above 0).
protocol: synth-seq1
scale: demo
seed: 0
backbone: minkloc3d
methods: [ft, incloud, lifelongpr]
overrides:
  - train.epochs=4
  - train.milestones=[3]
  - train.batch_size=16
  - train.batch_size_limit=32
  - memory.k_total=64
method_overrides:
  lifelongpr:
    - method.prompt_epochs=2
    - method.backbone_epochs=3
