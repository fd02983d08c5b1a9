# `lifelongpr demo`: synth-seq1 end to end on MinkLoc3D, about 14 minutes on 2 CPU cores (the dense
# MulRan-like training runs are most of it).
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
  # small batches at a higher rate: about 19 steps per epoch instead of 9, so each stage moves the
  # model as far towards its environment as the 10-minute budget allows. With fewer, smaller
  # steps every stage is still underfitted, training on any environment helps all of them, and
  # fine-tuning shows no forgetting (F -1.8 at batch 16-32 and lr 1e-3, seed 0; see the README)
  - train.batch_size=8
  - train.batch_size_limit=8
  - train.lr=3e-3
  - memory.k_total=32
method_overrides:
  lifelongpr:
    - method.prompt_epochs=1
    - method.backbone_epochs=4
    - method.milestones=[3]
