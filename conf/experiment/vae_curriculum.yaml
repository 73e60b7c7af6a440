# @package _global_
# The paper's VAE schedule: 16 -> 32 -> 64 frames on DM_8192v, 30,000 steps per subset,
# batch 16, lr 2e-4. The stage follows from the global step (resumes land in the right one).
defaults:
  - override /data: stages_curriculum
  - override /model: vae
  - override /trainer: gpu
  - override /logger: many

task_name: vae_curriculum
tags: [vae, curriculum]
trainer:
  max_steps: 90000  # 3 stages x data.steps_per_stage (30,000)
callbacks:
  lr_scaling:  # the paper's lr 2e-4 is for 32 GPUs (batch per GPU as data.batch_size)
    reference_world_size: 32
  model_checkpoint:
    every_n_train_steps: 2000
