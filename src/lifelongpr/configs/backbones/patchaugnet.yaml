# PatchAugNet without its patch feature augmentation module (6.5 M parameters).
model:
  backbone: patchaugnet
  params: {}
