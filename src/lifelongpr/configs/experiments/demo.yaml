# `lifelongpr demo`: synth-seq1 end to end on MinkLoc3D (FT, InCloud, LifelongPR), on 2 CPU cores.
# What it changes from the shipped recipes (`lifelongpr plan --protocol synth-seq1 --method M
# --set train.epoch_scale=0.075 ...` shows the result):
# - every phase's epochs x 0.075, milestones at the same fraction: the plain stages' 60 epochs
#   (x0.1 at 30) become 4 (at 2), LifelongPR's 40 + 40 (at 20) become 3 + 3 (at 2);
# - the first stage (the base model every method starts from) twice the plain stages' epochs, 9
#   (x0.1 at 4): the paper's method needs a backbone that starts strong, and with 4 epochs the
#   Oxford-like model was still underfitted (64.0% Recall@1 after its stage, 79.0% after FT had
#   trained on DCC-like: nothing to forget);
# - small batches at a higher rate: batch 8 (no growth) and every learning rate x3 (train.lr 3e-3;
#   LifelongPR's prompt / backbone / no-prompt rates 3e-3 / 6e-4 / 3e-3, the paper's 5:1 kept), so
#   each stage moves the model as far towards its environment as the short budget allows (with
#   fewer, smaller steps every stage stays underfitted and fine-tuning shows no forgetting);
# - 32 replay pairs instead of 256 (the demo's environments hold a few hundred submaps each).
protocol: synth-seq1
scale: demo
seed: 0
backbone: minkloc3d
methods: [ft, incloud, lifelongpr]
overrides:
  - train.epoch_scale=0.075
  - train.first_stage_epochs=120
  - train.first_stage_milestones=[60]
  - train.batch_size=8
  - train.batch_size_limit=8
  - train.lr=3e-3
  - memory.k_total=32
method_overrides:
  lifelongpr:
    - method.prompt_lr=3e-3
    - method.backbone_lr=6e-4
    - method.lr=3e-3
