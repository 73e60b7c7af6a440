# metrics.csv + hparams.yaml under <run>/csv/. A resume in the same run folder appends to
# metrics.csv (rows the interrupted attempt logged from the resumed step on are dropped: the
# resume logs those steps again).
csv:
  _target_: amm_lightning.cluster.AppendingCSVLogger
  save_dir: ${paths.output_dir}
  name: csv
  version: ""
