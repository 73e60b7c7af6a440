# vae_16f: one stage on the 16-frame DM_8192v subset (open-ended: trainer.max_steps stops it).
defaults:
  - dymesh_xl
  - _self_
stages:
  - {name: 16f, frames: 16, steps: null, train: DM_8192v_16f_train, val: DM_8192v_16f_val, test: DM_8192v_16f_test}
