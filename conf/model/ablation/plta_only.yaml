# @package _global_
# w/ (b) PLTA only: holistic trajectory, PLTA (L_hop 4, gamma 0.5), no normals.
# Tab. ablation_hybrid 'w/ (b) PLTA only', Tab. plta 'L_hop = 4' and 'gamma = 0.5'.
# One row of the ablation tables (amm_lightning/ablation/tables.py holds the tables; the
# switches below must match its row, tests/ablation checks). Everything else as vae.yaml.
# Package _global_ so that the row can name itself: `ablation.row` tags the run, names its
# folder in a sweep and is logged with the hyperparameters.
defaults:
  - /model/vae@model
  - _self_

ablation:
  row: plta_only
model:
  net:
    chunking: holistic
    neighbourhood: plta
    normal_mode: none
    tdgw: false
    l_hop: 4
    gamma: 0.5
    gamma_learnable: false
