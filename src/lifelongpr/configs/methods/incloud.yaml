# InCloud (Knights et al. 2022): random replay of 256 place pairs mixed into the new data, and
# structure-aware distillation against the frozen previous model, lambda 110 x w(epoch).
method:
  name: incloud
  lambda_kd: 110.0
  relaxation: true
memory:
  k_total: 256
  select: random
  forget: random
  infoq: false
