# @package _global_
# Fit a few batches repeatedly: the loss must go to ~0 if the model and loss are wired right.
# overfit_batches makes every epoch 2 batches long, so validation counts optimizer steps
# (every 100, and after the last by the final_validation callback) instead of epochs, and the
# loader is not rebuilt every 2 steps (the batches repeat anyway).
defaults:
  - default
trainer:
  overfit_batches: 2
  max_steps: 300
  log_every_n_steps: 10
  check_val_every_n_epoch: null
  val_check_interval: 100
  reload_dataloaders_every_n_epochs: 0
