# @package _global_
# PLTA with L_hop = 2 (bands 0..2: up to 4 hops), gamma 0.5; holistic, no normals.
# Tab. plta 'L_hop = 2'.
# One row of the ablation tables (amm_lightning/ablation/tables.py holds the tables; the
# switches below must match its row, tests/ablation checks). Everything else as vae.yaml.
# Package _global_ so that the row can name itself: `ablation.row` tags the run, names its
# folder in a sweep and is logged with the hyperparameters.
defaults:
  - /model/vae@model
  - _self_

ablation:
  row: plta_lhop2
model:
  net:
    chunking: holistic
    neighbourhood: plta
    normal_mode: none
    tdgw: false
    l_hop: 2
    gamma: 0.5
    gamma_learnable: false
