# FT: plain fine-tuning, no memory. Every stage as InCloud's release trains one (the `train`
# settings: Adam 1e-3, weight decay 1e-3, 60 epochs, x0.1 at 30; REFERENCE.md section 2).
method:
  name: ft
