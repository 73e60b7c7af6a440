defaults:
  - model_checkpoint
  - lr_monitor
  - model_summary
  - progress_bar
  - curriculum
  - _self_
