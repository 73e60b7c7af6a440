# @package _global_
# One ablation row at the vae_tiny scale on the demo shards (CPU, minutes): the row's
# switches (conf/model/ablation/<row>.yaml) on the tiny widths of conf/model/vae_tiny.yaml.
#   python -m amm_lightning.train -m +experiment=ablation/tiny model=ablation/baseline,ablation/plta_only
defaults:
  - /experiment/vae_tiny
  - override /model: ablation/baseline

task_name: ablation_tiny
tags: [vae, ablation, tiny, "${hydra:runtime.choices.model}"]
model:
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
