# @package _global_
# Normals fused after the neighbourhood layers; baseline otherwise.
# Tab. normal_pe 'Normal Enc3'.
# One row of the ablation tables (amm_lightning/ablation/tables.py holds the tables; the
# switches below must match its row, tests/ablation checks). Everything else as vae.yaml.
# Package _global_ so that the row can name itself: `ablation.row` tags the run, names its
# folder in a sweep and is logged with the hyperparameters.
defaults:
  - /model/vae@model
  - _self_

ablation:
  row: normal_enc3
model:
  net:
    chunking: holistic
    neighbourhood: one_ring
    normal_mode: enc3
    tdgw: false
    l_hop: 4
    gamma: 0.5
    gamma_learnable: false
