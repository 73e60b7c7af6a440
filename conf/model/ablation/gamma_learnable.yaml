# Tab. plta 'learn': learnable hop weights (initialised to ones), on the PLTA-only model.
# Paper Tab. ablation_hybrid / plta / normal_pe / chunk / tdgw; everything else as vae.yaml.
defaults:
  - /model/vae@_here_
  - _self_

net:
  chunking: holistic
  neighbourhood: plta
  normal_mode: none
  tdgw: false
  gamma: 1.0
  gamma_learnable: true
