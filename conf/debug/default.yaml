# @package _global_
# Base for the debug configs: one process on CPU, no workers, console-friendly logging.
task_name: debug
tags: [debug]
trainer:
  accelerator: cpu
  devices: 1
  detect_anomaly: false
data:
  num_workers: 0
