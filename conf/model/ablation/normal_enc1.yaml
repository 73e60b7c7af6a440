# Tab. normal_pe Normal Enc1: normals concatenated with xyz before the positional encoding; baseline otherwise.
# Paper Tab. ablation_hybrid / plta / normal_pe / chunk / tdgw; everything else as vae.yaml.
defaults:
  - /model/vae@_here_
  - _self_

net:
  chunking: holistic
  neighbourhood: one_ring
  normal_mode: enc1
  tdgw: false
