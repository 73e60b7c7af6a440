# @package _global_
# w/ (a) Flex + (d) TDGW: chunks blended in the overlaps; 1-ring attention, no normals.
# Tab. ablation_hybrid 'w/ (a) Flex (d) TDGW', Tab. tdgw 'w/ TDGW'.
# One row of the ablation tables (amm_lightning/ablation/tables.py holds the tables; the
# switches below must match its row, tests/ablation checks). Everything else as vae.yaml.
# Package _global_ so that the row can name itself: `ablation.row` tags the run, names its
# folder in a sweep and is logged with the hyperparameters.
defaults:
  - /model/vae@model
  - _self_

ablation:
  row: flex_tdgw
model:
  net:
    chunking: chunk
    neighbourhood: one_ring
    normal_mode: none
    tdgw: true
    l_hop: 4
    gamma: 0.5
    gamma_learnable: false
