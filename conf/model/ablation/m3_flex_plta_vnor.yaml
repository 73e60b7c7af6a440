# M3 = M2 + (c): chunks + PLTA + normals Enc2; no TDGW. (Full = model=vae.)
# Paper Tab. ablation_hybrid / plta / normal_pe / chunk / tdgw; everything else as vae.yaml.
defaults:
  - /model/vae@_here_
  - _self_

net:
  chunking: chunk
  neighbourhood: plta
  normal_mode: enc2
  tdgw: false
