# w/ (b) PLTA only: holistic trajectory, PLTA (L_hop 4, gamma 0.5), no normals.
# Paper Tab. ablation_hybrid / plta / normal_pe / chunk / tdgw; everything else as vae.yaml.
defaults:
  - /model/vae@_here_
  - _self_

net:
  chunking: holistic
  neighbourhood: plta
  normal_mode: none
  tdgw: false
