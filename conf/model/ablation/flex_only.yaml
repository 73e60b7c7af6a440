# @package _global_
# w/ (a) Flex only = M1: 24-frame chunks; 1-ring attention, no normals, no TDGW.
# Tab. ablation_hybrid 'w/ (a) Flex only' and 'M1', Tab. tdgw 'w/o TDGW'.
# One row of the ablation tables (amm_lightning/ablation/tables.py holds the tables; the
# switches below must match its row, tests/ablation checks). Everything else as vae.yaml.
# Package _global_ so that the row can name itself: `ablation.row` tags the run, names its
# folder in a sweep and is logged with the hyperparameters.
defaults:
  - /model/vae@model
  - _self_

ablation:
  row: flex_only
model:
  net:
    chunking: chunk
    neighbourhood: one_ring
    normal_mode: none
    tdgw: false
    l_hop: 4
    gamma: 0.5
    gamma_learnable: false
