# w/ (c) V_nor only: holistic trajectory, 1-ring attention, normals Enc2.
# Paper Tab. ablation_hybrid / plta / normal_pe / chunk / tdgw; everything else as vae.yaml.
defaults:
  - /model/vae@_here_
  - _self_

net:
  chunking: holistic
  neighbourhood: one_ring
  normal_mode: enc2
  tdgw: false
