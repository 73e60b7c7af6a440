# @package _global_
# Fit a few batches repeatedly: the loss must go to ~0 if the model and loss are wired right.
# overfit_batches makes every epoch 2 batches long, so validation counts optimizer steps
# (every 100, and after the last step by the final_validation callback) instead of epochs
# (every 2 steps), and the loss is logged every 2 steps (once per epoch).
defaults:
  - default
trainer:
  overfit_batches: 2
  max_steps: 300
  log_every_n_steps: 2
  check_val_every_n_epoch: null
  val_check_interval: 100
