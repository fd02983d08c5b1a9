# Training budget for synth-seq1 / synth-seq2 at the `small` scale (200 training submaps per
# environment) on 2 CPU cores. The paper's budgets (60 epochs; 40 + 40 for LifelongPR) are the
# method files' defaults; this file scales them down, and scales the replay memory with the data
# (the paper keeps 256 pairs of Oxford's 21,711 submaps; here 32 pairs of 200 per environment).
train:
  epochs: 6
  milestones: [4]
  first_stage_epochs: 10
  first_stage_milestones: [7]
  batch_size: 16
  batch_size_limit: 32
memory:
  k_total: 32
per_method:
  lifelongpr:
    method:
      prompt_epochs: 2
      backbone_epochs: 6
      milestones: [4]
