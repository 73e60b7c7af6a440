# @package _global_
# Tiny SGTT on the bundled demo shards, CPU, a few minutes. Needs the tiny VAE bundle:
#   python -m amm_lightning.train +experiment=vae_tiny export=true   (-> exports/vae_tiny)
# The mesh batches are encoded on the fly by the frozen VAE, in the rest-pose coordinates
# sampling uses (conf/data/demo_sgtt.yaml); for cached latents run encode_latents
# (conf/data/latents_demo.yaml) and add data=latents_demo.
defaults:
  - override /data: demo_sgtt
  - override /model: sgtt_tiny
  - override /trainer: cpu
  - override /logger: csv

task_name: sgtt_tiny
tags: [sgtt, tiny, demo]
trainer:
  max_steps: 300
  log_every_n_steps: 10
callbacks:
  latent_stats: null     # a VAE-only pass
  model_checkpoint:
    every_n_train_steps: 100
