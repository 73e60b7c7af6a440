# Cached latents of the demo shards (the tiny SGTT on the laptop):
#   python -m amm_lightning.encode_latents --bundle exports/vae_tiny --data-dir data/demo \
#       --shards DM_4096v_16f_train DM_4096v_16f_val DM_4096v_16f_test --out data/latents/demo
# Shards made by another VAE bundle than model.vae_bundle are refused at setup.
# Your own latents: data.data_dir=DIR (the encode_latents --out folder).
defaults:
  - demo
  - _self_
_target_: amm_lightning.data.latent_datamodule.SGTTDataModule
source: latents
data_dir: ${paths.data_dir}/latents/demo
vae_bundle: ${oc.select:model.vae_bundle,null}
