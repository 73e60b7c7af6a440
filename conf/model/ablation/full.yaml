# @package _global_
# Ours (Full): every component, the switches of conf/model/vae.yaml written out.
# Tab. ablation_hybrid 'Ours (Full)'.
# One row of the ablation tables (amm_lightning/ablation/tables.py holds the tables; the
# switches below must match its row, tests/ablation checks). Everything else as vae.yaml.
# Package _global_ so that the row can name itself: `ablation.row` tags the run, names its
# folder in a sweep and is logged with the hyperparameters.
defaults:
  - /model/vae@model
  - _self_

ablation:
  row: full
model:
  net:
    chunking: chunk
    neighbourhood: plta
    normal_mode: enc2
    tdgw: true
    l_hop: 4
    gamma: 0.5
    gamma_learnable: false
