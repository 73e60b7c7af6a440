model_checkpoint:
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${paths.output_dir}/checkpoints
  filename: "step{step:07d}"
  auto_insert_metric_name: false
  every_n_train_steps: 1000
  save_top_k: -1
  save_last: true
  save_on_train_epoch_end: false
  # a resume from an older checkpoint overwrites the files of the steps it redoes (and
  # last.ckpt) instead of writing last-v1.ckpt / step...-v1.ckpt next to them
  enable_version_counter: false
