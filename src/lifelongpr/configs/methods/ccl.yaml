# CCL (Cui et al. 2023): projection head + momentum key encoder + per-sample key bank, InfoNCE
# (T 0.07, K negatives outside the non-negatives), no triplet loss; replay (as many replayed samples
# as new ones) with similarity-distribution distillation on the replayed part. SGD lr 0.03.
method:
  name: ccl
  temperature: 0.07
  momentum: 0.99
  negatives_first: 10000
  negatives_later: 1000
  kd_temperature: 0.1
  lambda_kd: 1.0
  relaxation: true
  lr: 0.03
  sgd_momentum: 0.9
  weight_decay: 0.001
memory:
  k_total: 256
  select: random
  forget: random
  infoq: false
