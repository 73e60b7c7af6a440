# @package _global_
# A few steps of everything, with checkpoints and logs written.
defaults:
  - default
trainer:
  max_steps: 6
  limit_val_batches: 2
  log_every_n_steps: 1
callbacks:
  model_checkpoint:
    every_n_train_steps: 3
