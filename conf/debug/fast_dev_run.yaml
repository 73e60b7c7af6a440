# @package _global_
# One train and one val batch, no checkpoints or logger output: a smoke test of the whole loop.
# (Lightning 2.6's ModelCheckpoint still writes last.ckpt at the end of a fast_dev_run:
# the callback is removed here.)
defaults:
  - default
trainer:
  fast_dev_run: true
callbacks:
  model_checkpoint: null
