# Offline unless the environment says otherwise (WANDB_MODE=online on a machine with network);
# sync later with `wandb sync <run dir>/wandb/offline-run-*`.
wandb:
  _target_: lightning.pytorch.loggers.WandbLogger
  save_dir: ${paths.output_dir}
  project: amm_lightning
  name: ${task_name}
  group: ""
  tags: ${tags}
  offline: false
  mode: ${oc.env:WANDB_MODE,offline}
  log_model: false
