# @package _global_
# Ablation row "flex_tdgw" (conf/model/ablation/flex_tdgw.yaml), trained like vae_curriculum and
# evaluated on DM_8192v_64f_test / DM_50000v_64f_test as in the paper's ablation tables.
defaults:
  - /experiment/vae_curriculum
  - override /model: ablation/flex_tdgw

task_name: ablation_flex_tdgw
tags: [vae, ablation, flex_tdgw]
