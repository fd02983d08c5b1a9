# FT: plain fine-tuning, no memory. Optimiser as InCloud's step 0 (REFERENCE.md §2).
method:
  name: ft
