# Joint: trains on the union of all environments seen so far (the upper bound), each stage as FT's.
method:
  name: joint
