# @package _global_
# SGTT at paper size on one subset: cached latents of DM_8192v_16f (50,000 steps, batch 8,
# lr 2e-4), encoded with the VAE bundle model.vae_bundle (see conf/data/latents_curriculum.yaml).
defaults:
  - override /data: latents_16f
  - override /model: sgtt
  - override /trainer: gpu
  - override /logger: many

task_name: sgtt_16f
tags: [sgtt, 16f]
trainer:
  max_steps: 50000
callbacks:
  lr_scaling:  # the paper's lr 2e-4 is for 32 GPUs (batch per GPU as data.batch_size)
    reference_world_size: 32
  latent_stats: null
  model_checkpoint:
    every_n_train_steps: 2000
