# Cached latents of the demo shards (the tiny SGTT on the laptop), 16- and 32-frame windows
# (conf/data/demo_sgtt.yaml):
#   python -m amm_lightning.encode_latents --bundle exports/vae_tiny --data-dir data/demo \
#       --shards DM_4096v_{16,32}f_{train,val,test} \
#       --out data/latents/demo
# Shards made by another VAE bundle than model.vae_bundle are refused at setup.
# Your own latents: data.data_dir=DIR (the encode_latents --out folder).
defaults:
  - demo_sgtt
  - _self_
source: latents
data_dir: ${paths.data_dir}/latents/demo
stages:
  - {name: 16f+32f, frames: 32, train: [DM_4096v_16f_train, DM_4096v_32f_train],
     val: [DM_4096v_16f_val, DM_4096v_32f_val], test: [DM_4096v_16f_test, DM_4096v_32f_test]}
