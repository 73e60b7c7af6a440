defaults:
  - model_checkpoint
  - lr_monitor
  - model_summary
  - progress_bar
  - curriculum
  - latent_stats
  - final_validation
  - lr_scaling
  - _self_
