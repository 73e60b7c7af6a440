# Primary config: python -m amm_lightning.train [experiment=NAME] [overrides]
# Order matters: an experiment overrides the groups above it, and `debug` comes after the
# experiment so that debug=limit|fast_dev_run|overfit|profiler wins over its step counts
# (as in lightning-hydra-template). The train entry also accepts `+experiment=NAME`
# (rewritten to `experiment=NAME`; Hydra itself refuses `+` for a group in this list).
defaults:
  - _self_
  - data: demo
  - model: vae_tiny
  - callbacks: default
  - logger: csv
  - trainer: cpu
  - paths: default
  - hydra: default
  - experiment: null
  - debug: null

task_name: train
tags: [dev]
seed: 42
train: true
test: false
# checkpoint to resume from: a path; "last" = this run folder's readable checkpoint with the
# highest step (checkpoints/*.ckpt and SIGUSR1's hpc_ckpt_*.ckpt); null = fresh, except under
# SLURM where null behaves like "last" (a requeued job resumes by itself)
ckpt_path: null
# write the (EMA) weights as a safetensors bundle to paths.export_dir/task_name after fit;
# a folder that already holds files is refused at the start unless export_overwrite=true
export: false
export_overwrite: false
# CPU runs on Linux: fix glibc's mmap threshold (MB) so freed activations go back to the
# system instead of a fragmented heap (~17% lower peak RSS for ~8% step time); null = off
malloc_mmap_threshold_mb: null
# a config/data error ends with one line and exit status 2; true: show its traceback
# (HYDRA_FULL_ERROR=1 does the same)
debug_traceback: false
