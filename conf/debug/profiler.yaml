# @package _global_
defaults:
  - default
trainer:
  max_steps: 20
  profiler: simple
