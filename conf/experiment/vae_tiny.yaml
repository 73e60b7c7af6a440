# @package _global_
# Tiny DyMeshVAE-Flex on the bundled demo shards, CPU, a few minutes (what `make demo` runs).
defaults:
  - override /data: demo
  - override /model: vae_tiny
  - override /trainer: cpu
  - override /logger: csv

task_name: vae_tiny
tags: [vae, tiny, demo]
trainer:
  max_steps: 300
  log_every_n_steps: 10
  # a full validation (93 samples, new meshes' hop bands built in the main process) after
  # every 50-step epoch cost minutes of the demo's budget; 4 batches (16 samples) take seconds
  # and still show whether the model has left the rest pose (val/ave vs val/static_ave)
  limit_val_batches: 4
callbacks:
  model_checkpoint:
    every_n_train_steps: 100
