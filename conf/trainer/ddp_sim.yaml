# Two CPU processes with the gloo backend: exercises the distributed code paths on a laptop/CI.
defaults:
  - default
accelerator: cpu
devices: 2
strategy:
  _target_: lightning.pytorch.strategies.DDPStrategy
  process_group_backend: gloo
  find_unused_parameters: false
