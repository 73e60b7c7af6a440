# @package _global_
# Ablation row "gamma_learnable" (conf/model/ablation/gamma_learnable.yaml), trained like vae_curriculum and
# evaluated on DM_8192v_64f_test / DM_50000v_64f_test as in the paper's ablation tables.
defaults:
  - /experiment/vae_curriculum
  - override /model: ablation/gamma_learnable

task_name: ablation_gamma_learnable
tags: [vae, ablation, gamma_learnable]
