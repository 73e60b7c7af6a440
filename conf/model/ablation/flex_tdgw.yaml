# w/ (a) Flex + (d) TDGW: chunks blended in the overlaps; 1-ring attention, no normals.
# Paper Tab. ablation_hybrid / plta / normal_pe / chunk / tdgw; everything else as vae.yaml.
defaults:
  - /model/vae@_here_
  - _self_

net:
  chunking: chunk
  neighbourhood: one_ring
  normal_mode: none
  tdgw: true
