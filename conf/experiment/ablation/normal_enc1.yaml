# @package _global_
# Ablation row "normal_enc1" (conf/model/ablation/normal_enc1.yaml), trained like vae_curriculum and
# evaluated on DM_8192v_64f_test / DM_50000v_64f_test as in the paper's ablation tables.
defaults:
  - /experiment/vae_curriculum
  - override /model: ablation/normal_enc1

task_name: ablation_normal_enc1
tags: [vae, ablation, normal_enc1]
