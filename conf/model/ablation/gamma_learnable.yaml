# @package _global_
# PLTA, L_hop 4, learnable band weights (initialised to ones); holistic, no normals.
# Tab. plta 'gamma = learn'.
# One row of the ablation tables (amm_lightning/ablation/tables.py holds the tables; the
# switches below must match its row, tests/ablation checks). Everything else as vae.yaml.
# Package _global_ so that the row can name itself: `ablation.row` tags the run, names its
# folder in a sweep and is logged with the hyperparameters.
defaults:
  - /model/vae@model
  - _self_

ablation:
  row: gamma_learnable
model:
  net:
    chunking: holistic
    neighbourhood: plta
    normal_mode: none
    tdgw: false
    l_hop: 4
    gamma: 1.0
    gamma_learnable: true
