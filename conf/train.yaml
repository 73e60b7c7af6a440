# Primary config: python -m amm_lightning.train [+experiment=NAME] [overrides]
# `experiment` is deliberately absent from the defaults so that `+experiment=...` composes.
defaults:
  - _self_
  - data: demo
  - model: vae_tiny
  - callbacks: default
  - logger: csv
  - trainer: cpu
  - paths: default
  - hydra: default
  - debug: null

task_name: train
tags: [dev]
seed: 42
train: true
test: false
# checkpoint to resume from: a path, "last" (this run dir's checkpoints/last.ckpt), or null
ckpt_path: null
# write the (EMA) weights as a safetensors bundle under paths.export_dir after fit
export: false
# CPU runs on Linux: fix glibc's mmap threshold (MB) so freed activations go back to the
# system instead of a fragmented heap (~17% lower peak RSS for ~8% step time); null = off
malloc_mmap_threshold_mb: null
