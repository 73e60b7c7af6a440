# @package _global_
# Baseline (conference DyMeshVAE): holistic trajectory, 1-ring attention, no normals, no TDGW.
# Tab. ablation_hybrid 'Baseline', Tab. plta 'L_hop = 1', Tab. normal_pe 'No Normal'.
# One row of the ablation tables (amm_lightning/ablation/tables.py holds the tables; the
# switches below must match its row, tests/ablation checks). Everything else as vae.yaml.
# Package _global_ so that the row can name itself: `ablation.row` tags the run, names its
# folder in a sweep and is logged with the hyperparameters.
defaults:
  - /model/vae@model
  - _self_

ablation:
  row: baseline
model:
  net:
    chunking: holistic
    neighbourhood: one_ring
    normal_mode: none
    tdgw: false
    l_hop: 4
    gamma: 0.5
    gamma_learnable: false
