# Tiny SGTT for CPU tests and the laptop demo (SGTT_PRESETS["tiny"]: width 64, 2 blocks,
# 4 heads), on the tiny VAE bundle that `+experiment=vae_tiny export=true` writes.
defaults:
  - sgtt
  - _self_

net:
  width: 64
  depth: 2
  heads: 4
  mlp_ratio: 2.0

vae_bundle: ${paths.export_dir}/vae_tiny

optimizer:
  lr: 1.0e-3

scheduler:
  warmup_steps: 20

ema_decay: 0.99
ema_start_step: 0
sample_num: 1
sample_steps: 8
