# data.batch_size is per GPU; the lr is scaled by rule(k), k = ranks x accumulate_grad_batches
# / reference_world_size (the rank count the config's lr was tuned for: 1 for the tiny CPU
# configs, 32 for the paper-size experiments, which set it). rule: sqrt | linear | none
lr_scaling:
  _target_: amm_lightning.modules.callbacks.LRScaling
  rule: sqrt
  reference_world_size: 1
