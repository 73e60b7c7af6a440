# Tiny DyMeshVAE-Flex for CPU tests and the laptop demo: the paper's architecture with
# small widths (width 48, 2 heads, 2 decoder blocks). Everything else as in vae.yaml.
defaults:
  - vae
  - _self_

net:
  preset: tiny
  width: 48
  num_heads: 2
  dec_blocks: 2

optimizer:
  lr: 1.0e-3

scheduler:
  warmup_steps: 20

ema_decay: 0.99
ema_start_step: 0
