# M2 = M1 + (b): chunks + PLTA; no normals, no TDGW.
# Paper Tab. ablation_hybrid / plta / normal_pe / chunk / tdgw; everything else as vae.yaml.
defaults:
  - /model/vae@_here_
  - _self_

net:
  chunking: chunk
  neighbourhood: plta
  normal_mode: none
  tdgw: false
