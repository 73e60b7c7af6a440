# @package _global_
# Ablation row "m3_flex_plta_vnor" (conf/model/ablation/m3_flex_plta_vnor.yaml), trained like vae_curriculum and
# evaluated on DM_8192v_64f_test / DM_50000v_64f_test as in the paper's ablation tables.
defaults:
  - /experiment/vae_curriculum
  - override /model: ablation/m3_flex_plta_vnor

task_name: ablation_m3_flex_plta_vnor
tags: [vae, ablation, m3_flex_plta_vnor]
