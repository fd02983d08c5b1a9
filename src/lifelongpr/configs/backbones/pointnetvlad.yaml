# PointNetVLAD (19.8 M parameters).
model:
  backbone: pointnetvlad
  params: {}
