_target_: lightning.pytorch.Trainer
default_root_dir: ${paths.output_dir}
# training is step-based (curriculum stages are in steps); epochs are loader reload points
max_epochs: -1
max_steps: 1000
val_check_interval: null
check_val_every_n_epoch: 1
log_every_n_steps: 10
gradient_clip_val: 1.0
gradient_clip_algorithm: norm
accumulate_grad_batches: 1
# the datamodule rebuilds its stream each epoch so a curriculum stage switch takes effect
reload_dataloaders_every_n_epochs: 1
precision: 32-true
accelerator: cpu
devices: 1
num_nodes: 1
deterministic: false
benchmark: false
num_sanity_val_steps: 0
# listed so that command-line overrides need no "+"
limit_train_batches: null
limit_val_batches: null
limit_test_batches: null
fast_dev_run: false
overfit_batches: 0.0
profiler: null
detect_anomaly: false
use_distributed_sampler: false  # webdataset splits shards by rank itself
