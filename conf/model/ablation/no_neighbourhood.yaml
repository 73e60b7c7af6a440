# @package _global_
# No neighbourhood layers at all (no PLTA / 1-ring blocks); holistic, no normals.
# Tab. plta 'L_hop = 0' (see docs/ABLATIONS.md for the L_hop numbering).
# One row of the ablation tables (amm_lightning/ablation/tables.py holds the tables; the
# switches below must match its row, tests/ablation checks). Everything else as vae.yaml.
# Package _global_ so that the row can name itself: `ablation.row` tags the run, names its
# folder in a sweep and is logged with the hyperparameters.
defaults:
  - /model/vae@model
  - _self_

ablation:
  row: no_neighbourhood
model:
  net:
    chunking: holistic
    neighbourhood: none
    normal_mode: none
    tdgw: false
    l_hop: 4
    gamma: 0.5
    gamma_learnable: false
