# w/ (a) Flex only = M1: 24-frame chunks; 1-ring attention, no normals, no TDGW.
# Paper Tab. ablation_hybrid / plta / normal_pe / chunk / tdgw; everything else as vae.yaml.
defaults:
  - /model/vae@_here_
  - _self_

net:
  chunking: chunk
  neighbourhood: one_ring
  normal_mode: none
  tdgw: false
