# The research setting: synth-seq1 / synth-seq2 at the `small` scale (200 training submaps per
# environment, 500 for the MulRan-like and Wuhan-like ones) on 2 CPU cores. It shrinks the shipped recipes (the
# method files) and keeps their proportions: every phase's epochs x 0.1 with milestones at the same
# fraction (plain stages 60 -> 6 epochs, x0.1 at 3; LifelongPR 40 + 40 -> 4 + 4, at 2; CCL 200 ->
# 20 per stage, at 12 and 16), and the replay memory made smaller, though not in proportion: 32
# place pairs against 200-500 training submaps per environment (6-16%), where the paper keeps
# 256 of Oxford's 21,711 (1.2%). In proportion it would hold 2-6 pairs. With it InCloud ends
# level with Joint on synth-seq1 (docs/results.md), so the room above InCloud is small.
# A tenth of the epochs is about a hundredth of the paper's steps per stage, and at the shipped
# rates the continual updates then barely move the model (FT forgot 6.3 +- 7.1 points on
# synth-seq1 and 0.5 +- 2.0 on synth-seq2). So the continual stages run at ten times their
# recipes' rates (`lr_scale`: every method alike, the ratios inside each recipe kept), in batches
# of 8 (no growth) for more steps, after a base model trained at 3e-3. The levers were chosen
# with FT alone (docs/results.md, "The forgetting regime").
# `lifelongpr plan --protocol synth-seq1 --method M --config small` prints the result.
train:
  epoch_scale: 0.1
  batch_size: 8
  batch_size_limit: 8
  first_stage_lr: 0.003
  lr_scale: 10.0
memory:
  k_total: 32
