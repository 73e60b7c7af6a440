# Per-channel latent mean/std (float64, merged correctly over DDP ranks) written next to the
# checkpoints at the end of fit; export copies it into the bundle for SGTT.
latent_stats:
  _target_: amm_lightning.modules.callbacks.LatentStatsCallback
  dirpath: null
  max_batches: 64
  stream: val
  use_ema: true
