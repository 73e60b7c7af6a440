# @package _global_
# Ablation row "flex_only" (conf/model/ablation/flex_only.yaml), trained like vae_curriculum and
# evaluated on DM_8192v_64f_test / DM_50000v_64f_test as in the paper's ablation tables.
defaults:
  - /experiment/vae_curriculum
  - override /model: ablation/flex_only

task_name: ablation_flex_only
tags: [vae, ablation, flex_only]
