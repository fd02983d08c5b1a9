# LifelongPR: InfoQ-allocated (tau 4) greedy replay selection and greedy forgetting, a prompt module
# trained in two stages (prompt only, Adam 1e-3; then backbone only, Adam 2e-4), and InCloud's
# structure-aware distillation on the replayed half of each batch (REFERENCE.md §2).
method:
  name: lifelongpr
  lambda_kd: 110.0
  relaxation: true
  prompt: true
  training_strategy: two-stage
  prompt_lr: 0.001
  backbone_lr: 0.0002
  num_prompts: 64
  prompt_width: 8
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
  features: descriptor
