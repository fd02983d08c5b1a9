# InCloud (Knights et al. 2022): random replay of 256 place pairs mixed into the new data, and
# structure-aware distillation against the frozen previous model, lambda 110 x w(epoch). Every step
# trains as the first (the release's config/default.yaml: Adam 1e-3, weight decay 1e-3, 60 epochs,
# x0.1 at 30, the `train` settings here); scripts/train_MinkLoc3D_InCloud_4step.sh sets the weight 110.
method:
  name: incloud
  lambda_kd: 110.0
  relaxation: true
memory:
  k_total: 256
  select: random
  forget: random
  infoq: false
