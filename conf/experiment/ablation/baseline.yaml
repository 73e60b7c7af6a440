# @package _global_
# Ablation row "baseline" (conf/model/ablation/baseline.yaml), trained like vae_curriculum and
# evaluated on DM_8192v_64f_test / DM_50000v_64f_test as in the paper's ablation tables.
defaults:
  - /experiment/vae_curriculum
  - override /model: ablation/baseline

task_name: ablation_baseline
tags: [vae, ablation, baseline]
