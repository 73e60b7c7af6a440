# vae_32f: one stage on the 32-frame DM_8192v subset (open-ended: trainer.max_steps stops it).
defaults:
  - dymesh_xl
  - _self_
stages:
  - {name: 32f, frames: 32, steps: null, train: DM_8192v_32f_train, val: DM_8192v_32f_val, test: DM_8192v_32f_test}
