# @package _global_
# Ablation row "no_neighbourhood" (conf/model/ablation/no_neighbourhood.yaml), trained like vae_curriculum and
# evaluated on DM_8192v_64f_test / DM_50000v_64f_test as in the paper's ablation tables.
defaults:
  - /experiment/vae_curriculum
  - override /model: ablation/no_neighbourhood

task_name: ablation_no_neighbourhood
tags: [vae, ablation, no_neighbourhood]
