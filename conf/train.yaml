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
