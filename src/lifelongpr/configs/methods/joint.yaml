# Joint: trains on the union of all environments seen so far (the upper bound).
method:
  name: joint
