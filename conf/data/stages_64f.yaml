# vae_64f: one stage on the 64-frame DM_8192v subset (open-ended: trainer.max_steps stops it).
defaults:
  - dymesh_xl
  - _self_
stages:
  - {name: 64f, frames: 64, steps: null, train: DM_8192v_64f_train, val: DM_8192v_64f_val, test: DM_8192v_64f_test}
