# `lifelongpr demo`: synth-seq1 end to end on MinkLoc3D (FT and LifelongPR), under 10 minutes on
# 2 CPU cores. `lifelongpr demo --methods ft,incloud,lifelongpr` adds InCloud (about 2.5 minutes
# more). What it changes from the shipped recipes (`lifelongpr plan --protocol synth-seq1
# --method M --set train.epoch_scale=0.075 ...` shows the result):
# - every phase's epochs x 0.075: the plain stages' 60 epochs become 4, LifelongPR's 40 + 40
#   become 3 + 3 (x0.1 at 2 of 3, the recipe's fraction);
# - the plain stages drop their rate late, at 3 of 4 epochs (train.milestones [50] of 60) rather
#   than at the recipe's half: with 4-epoch stages the half leaves 2 epochs at the full rate, too
#   few to move the model towards a new environment, and fine-tuning showed no forgetting
#   (FT F 2.6 on the former, larger demo data, seed 0; 10.7 with the late drop). On this data
#   seed 0 gives FT F 0.2 (9 minutes wall): the synthetic domains do not yet make fine-tuning
#   forget reliably, whatever the schedule (docs/results.md, "The forgetting regime");
# - the first stage (the base model every method starts from) 18 epochs, x0.1 at 15: the paper's
#   method needs a backbone that starts strong, and FT can only forget what it learned;
# - small batches at a higher rate: batch 8 (no growth) and every learning rate x3 (train.lr 3e-3;
#   LifelongPR's prompt / backbone / no-prompt rates 3e-3 / 6e-4 / 3e-3, the paper's 5:1 kept);
# - 32 replay pairs instead of 256 (the demo's environments hold 80-200 training submaps each).
# Its time and table on 2 quiet cores: docs/results.md, "The demo (current settings)".
protocol: synth-seq1
scale: demo
seed: 0
backbone: minkloc3d
methods: [ft, lifelongpr]
overrides:
  - train.epoch_scale=0.075
  - train.first_stage_epochs=240
  - train.first_stage_milestones=[200]
  - train.milestones=[50]
  - train.batch_size=8
  - train.batch_size_limit=8
  - train.lr=3e-3
  - memory.k_total=32
method_overrides:
  lifelongpr:
    - method.prompt_lr=3e-3
    - method.backbone_lr=6e-4
    - method.lr=3e-3
