# Baseline (conference DyMeshVAE): holistic trajectory, 1-ring attention, no normals, no TDGW.
# Paper Tab. ablation_hybrid / plta / normal_pe / chunk / tdgw; everything else as vae.yaml.
defaults:
  - /model/vae@_here_
  - _self_

net:
  chunking: holistic
  neighbourhood: one_ring
  normal_mode: none
  tdgw: false
