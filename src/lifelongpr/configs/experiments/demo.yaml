# `lifelongpr demo`: synth-seq1 end to end on MinkLoc3D, sized for about 10 minutes on 2 CPU cores.
# The base model (first stage) trains longer, as the paper starts from a backbone trained on Oxford.
protocol: synth-seq1
scale: demo
seed: 0
backbone: minkloc3d
methods: [ft, incloud, lifelongpr]
overrides:
  - train.epochs=5
  - train.milestones=[4]
  - train.first_stage_epochs=8
  - train.first_stage_milestones=[6]
  - train.batch_size=16
  - train.batch_size_limit=32
  - memory.k_total=32
method_overrides:
  lifelongpr:
    - method.prompt_epochs=1
    - method.backbone_epochs=4
    - method.milestones=[3]
