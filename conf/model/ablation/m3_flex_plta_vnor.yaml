# @package _global_
# M3 = M2 + (c): chunks + PLTA + normals Enc2; no TDGW.
# Tab. ablation_hybrid 'M3: M2 + (c)'.
# One row of the ablation tables (amm_lightning/ablation/tables.py holds the tables; the
# switches below must match its row, tests/ablation checks). Everything else as vae.yaml.
# Package _global_ so that the row can name itself: `ablation.row` tags the run, names its
# folder in a sweep and is logged with the hyperparameters.
defaults:
  - /model/vae@model
  - _self_

ablation:
  row: m3_flex_plta_vnor
model:
  net:
    chunking: chunk
    neighbourhood: plta
    normal_mode: enc2
    tdgw: false
    l_hop: 4
    gamma: 0.5
    gamma_learnable: false
