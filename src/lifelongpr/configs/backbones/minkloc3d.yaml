# MinkLoc3D v1 (1.06 M parameters) on the pure-torch sparse convolution (backend: torch | spconv | minkowski).
model:
  backbone: minkloc3d
  params:
    backend: torch
