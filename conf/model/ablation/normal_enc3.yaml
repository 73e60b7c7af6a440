# Tab. normal_pe Normal Enc3: normals fused after the neighbourhood layers; baseline otherwise.
# Paper Tab. ablation_hybrid / plta / normal_pe / chunk / tdgw; everything else as vae.yaml.
defaults:
  - /model/vae@_here_
  - _self_

net:
  chunking: holistic
  neighbourhood: one_ring
  normal_mode: enc3
  tdgw: false
