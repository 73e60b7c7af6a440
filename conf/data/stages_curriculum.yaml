# vae_curriculum: 16 -> 32 -> 64 frames, 30,000 steps each, batch 16 (= dymesh_xl).
defaults:
  - dymesh_xl
  - _self_
