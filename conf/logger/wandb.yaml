# Offline unless the environment says otherwise (WANDB_MODE=online on a machine with network);
# sync later with `wandb sync <run dir>/wandb/offline-run-*`.
# One wandb run per run folder: the id is recorded in <run>/logger_run_id (first attempt: a hash
# of the folder path), so a SLURM requeue or a manual resume into the same folder continues it.
wandb:
  _target_: lightning.pytorch.loggers.WandbLogger
  save_dir: ${paths.output_dir}
  project: amm_lightning
  name: ${task_name}
  group: ""
  tags: ${tags}
  id: ${amm_run_id:${paths.output_dir}}
  resume: allow
  offline: false
  mode: ${oc.env:WANDB_MODE,offline}
  log_model: false
