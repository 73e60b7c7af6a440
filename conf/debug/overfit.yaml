# @package _global_
# Fit a few batches repeatedly: the loss must go to ~0 if the model and loss are wired right.
defaults:
  - default
trainer:
  overfit_batches: 2
  max_steps: 300
  log_every_n_steps: 10
