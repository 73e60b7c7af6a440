# @package _global_
# One ablation row of the paper (Tab. ablation_hybrid / plta / normal_pe), trained like
# vae_curriculum and evaluated on DM_8192v_64f_test / DM_50000v_64f_test. The row is the
# model choice (conf/model/ablation/<row>.yaml; default: the baseline). One row:
#   python -m amm_lightning.train +experiment=ablation/curriculum model=ablation/plta_only
# A table (Hydra multirun, one job per row, sequential locally):
#   python -m amm_lightning.train -m +experiment=ablation/curriculum \
#     model=ablation/baseline,ablation/flex_only,ablation/plta_only,ablation/vnor_only,ablation/m2_flex_plta,ablation/m3_flex_plta_vnor,vae
defaults:
  - /experiment/vae_curriculum
  - override /model: ablation/baseline

task_name: ablation
tags: [vae, ablation, "${hydra:runtime.choices.model}"]
