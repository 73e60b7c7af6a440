# @package _global_
# DyMeshVAE-Flex at paper size on one subset: DM_8192v_64f (30,000 steps, batch 16, lr 2e-4).
defaults:
  - override /data: stages_64f
  - override /model: vae
  - override /trainer: gpu
  - override /logger: many

task_name: vae_64f
tags: [vae, 64f]
trainer:
  max_steps: 30000
callbacks:
  lr_scaling:  # the paper's lr 2e-4 is for 32 GPUs (batch per GPU as data.batch_size)
    reference_world_size: 32
  model_checkpoint:
    every_n_train_steps: 2000
