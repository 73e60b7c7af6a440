# Tab. plta, L_hop = 0 row read as no neighbourhood layers; holistic, no normals (the table's baseline).
# Paper Tab. ablation_hybrid / plta / normal_pe / chunk / tdgw; everything else as vae.yaml.
defaults:
  - /model/vae@_here_
  - _self_

net:
  chunking: holistic
  neighbourhood: none
  normal_mode: none
  tdgw: false
