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
callbacks:
  model_checkpoint:
    every_n_train_steps: 100
