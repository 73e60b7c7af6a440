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

# 300 demo steps (issue 9, measured on DM_4096v_16f_test, static AVE 0.0800): the model leaves
# the rest pose only after ~150 steps and is still improving at 300, so a 0.99 EMA (a ~100-step
# average) lags: EMA 0.0602 vs live weights 0.0543. 0.9 averages the last ~10 steps only.
# lr 3e-3 was worse than 1e-3 (still the rest pose at step 200: test AVE 0.0803 EMA / 0.0810 live).
ema_decay: 0.9
ema_start_step: 0
