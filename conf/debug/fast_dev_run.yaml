# @package _global_
# One train and one val batch, no checkpoints or logger output: a smoke test of the whole loop.
defaults:
  - default
trainer:
  fast_dev_run: true
