# LifelongPR (paper "Implementation details"; REFERENCE.md section 2). The first stage is plain
# training with the `train` settings (60 epochs, Adam 1e-3, x0.1 at 30). Each later stage trains the
# prompt only (Adam 1e-3, 40 epochs), then the backbone only (Adam 2e-4, 40 epochs), x0.1 at epoch 20
# in each, with InCloud's structure-aware distillation (lambda 110 x w(epoch), w restarting with each
# phase) on the replayed half of each batch. Without the prompt: one phase, Adam 1e-3, 40 epochs.
# Replay: InfoQ-allocated (tau 4) greedy selection and greedy forgetting of 256 place pairs.
# `lifelongpr plan --protocol seq1 --method lifelongpr` prints the resulting schedule.
method:
  name: lifelongpr
  lambda_kd: 110.0
  relaxation: true
  prompt: true
  training_strategy: two-stage
  prompt_epochs: 40
  backbone_epochs: 40
  epochs: 40          # the one phase without the prompt, and one-stage's
  prompt_lr: 0.001
  backbone_lr: 0.0002
  lr: 0.001           # without the prompt
  weight_decay: 0.001 # the paper gives none; the release's optimisers use 1e-3
  num_prompts: 64
  prompt_width: 8
  teacher_prompt: false
memory:
  k_total: 256
  select: greedy
  forget: greedy
  infoq: true
  tau: 4.0
  alpha: 4.0
  gamma: 0.2
  eps: 1.0e-6
  d_thr: 1000.0
  diversity: spatial+feature
