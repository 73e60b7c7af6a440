# The demo's generator data: the demo shards as the SGTT sees them (SGTTDataModule, source
# raw: encoded on the fly by the frozen VAE), in the rest-pose coordinates sampling uses, and
# 16- and 32-frame windows mixed in one stage (one chunk count per batch), so temporal
# attention learns across a chunk boundary: the demo samples 32-64 frames.
defaults:
  - demo
  - _self_
_target_: amm_lightning.data.latent_datamodule.SGTTDataModule
source: raw
normalise: rest
vae_bundle: ${oc.select:model.vae_bundle,null}
stages:
  - {name: 16f+32f, frames: 32, train: [DM_4096v_16f_train, DM_4096v_32f_train],
     val: [DM_4096v_16f_val, DM_4096v_32f_val], test: [DM_4096v_16f_test, DM_4096v_32f_test]}
