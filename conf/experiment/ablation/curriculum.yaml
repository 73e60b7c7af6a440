# @package _global_
# One ablation row of the paper (Tab. ablation_hybrid / plta / normal_pe / tdgw), trained
# like vae_curriculum (16 -> 32 -> 64 frames on DM_8192v, 30k steps each) and tested on
# the last stage's test split (DM_8192v_64f_test). The row is the model option
# (conf/model/ablation/<row>.yaml; default: the baseline). One row:
#   python -m amm_lightning.train +experiment=ablation/curriculum model=ablation/plta_only
# A whole table (sequential locally; on SLURM add hydra/launcher=submitit_slurm):
#   python -m amm_lightning.ablation sweep hybrid [--print] [overrides]
# The row -> config mapping and the L_hop numbering: docs/ABLATIONS.md.
defaults:
  - /experiment/vae_curriculum
  - override /model: ablation/baseline
  - _self_

task_name: ablation
test: true
optimized_metric: test/ave
# export=true writes each row's bundle into its own run folder (RUN/export/<task_name>), for
# amm-eval on more test sets (docs/ABLATIONS.md)
export: true
paths:
  export_dir: ${paths.output_dir}/export
ablation:
  table: null  # set by the sweep command (ablation.table=hybrid); the row comes from the model option
tags: [vae, ablation, "${ablation.row}", "table=${ablation.table}"]
hydra:
  sweep:
    dir: ${paths.log_dir}/${task_name}/${ablation.table}_${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}_${ablation.row}
