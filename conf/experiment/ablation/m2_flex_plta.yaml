# @package _global_
# Ablation row "m2_flex_plta" (conf/model/ablation/m2_flex_plta.yaml), trained like vae_curriculum and
# evaluated on DM_8192v_64f_test / DM_50000v_64f_test as in the paper's ablation tables.
defaults:
  - /experiment/vae_curriculum
  - override /model: ablation/m2_flex_plta

task_name: ablation_m2_flex_plta
tags: [vae, ablation, m2_flex_plta]
