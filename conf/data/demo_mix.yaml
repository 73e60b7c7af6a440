# Laptop demo, 16- and 32-frame windows mixed in one stage (batches bucketed by chunk count:
# one-chunk and two-chunk batches), so the VAE also learns the chunks after the first
# (24 real frames, TDGW overlap) that a 16-frame-only run never sees.
defaults:
  - demo
  - _self_
stages:
  - {name: 16-32f, frames: 32, train: [DM_4096v_16f_train, DM_4096v_32f_train], val: DM_4096v_16f_val, test: DM_4096v_16f_test}
