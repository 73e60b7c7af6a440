# @package _global_
# The paper's SGTT schedule: 16 -> 32 -> 64 frames on the cached latents of DM_8192v,
# 50,000 steps per subset, batch 8, lr 2e-4. The stage follows from the global step.
defaults:
  - override /data: latents_curriculum
  - override /model: sgtt
  - override /trainer: gpu
  - override /logger: many

task_name: sgtt_curriculum
tags: [sgtt, curriculum]
trainer:
  max_steps: 150000  # 3 stages x data.steps_per_stage (50,000)
callbacks:
  lr_scaling:  # the paper's lr 2e-4 is for 32 GPUs (batch per GPU as data.batch_size)
    reference_world_size: 32
  latent_stats: null
  model_checkpoint:
    every_n_train_steps: 2000
