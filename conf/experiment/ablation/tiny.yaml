# @package _global_
# One ablation row at the vae_tiny scale on the demo shards (CPU, minutes): the row's
# switches (conf/model/ablation/<row>.yaml) on the tiny widths of conf/model/vae_tiny.yaml,
# then a test pass on the demo test split. A whole table (docs/ABLATIONS.md):
#   python -m amm_lightning.ablation sweep hybrid --tiny --print    # prints the command
#   python -m amm_lightning.ablation sweep hybrid --tiny            # runs it (sequentially)
#   python -m amm_lightning.ablation report runs/ablation_tiny/hybrid_<time> --table hybrid
defaults:
  - /experiment/vae_tiny
  - override /model: ablation/baseline
  - _self_

task_name: ablation_tiny
test: true
# what the train entry returns to a Hydra sweeper (e.g. Optuna) for this run
optimized_metric: test/ave
# export=true writes each row's bundle into its own run folder (RUN/export/<task_name>), for
# amm-eval on more test sets (docs/ABLATIONS.md)
export: false
paths:
  export_dir: ${paths.output_dir}/export
ablation:
  table: null  # set by the sweep command (ablation.table=hybrid); the row comes from the model option
tags: [vae, ablation, tiny, "${ablation.row}", "table=${ablation.table}"]
model:
  net:
    preset: tiny
    width: 48
    num_heads: 2
    dec_blocks: 2
  optimizer:
    lr: 1.0e-3
  scheduler:
    warmup_steps: 20
  ema_decay: 0.99
  ema_start_step: 0
hydra:
  sweep:
    # one folder per table sweep, one sub-folder per row: <job number>_<row>
    dir: ${paths.log_dir}/${task_name}/${ablation.table}_${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}_${ablation.row}
