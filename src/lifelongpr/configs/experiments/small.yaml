# Training budget for synth-seq1 / synth-seq2 at the `small` scale (200 training submaps per
# environment) on 2 CPU cores. It shrinks the shipped recipes (the method files) and keeps their
# proportions: every phase's epochs x 0.1 with milestones at the same fraction (plain stages
# 60 -> 6 epochs, x0.1 at 3; LifelongPR 40 + 40 -> 4 + 4, at 2; CCL 200 -> 20 per stage, at 12 and
# 16), batches of 16 growing to 32 at most, and the replay memory scaled with the data (the
# paper keeps 256 pairs of Oxford's 21,711 submaps; here 32 pairs of 200 per environment).
# `lifelongpr plan --protocol synth-seq1 --method M --config small` prints the result.
train:
  epoch_scale: 0.1
  batch_size: 16
  batch_size_limit: 32
memory:
  k_total: 32
