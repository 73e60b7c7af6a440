# DyMeshVAE-Flex at paper size (Sec. "Implementation Details"): width 256, latent 32,
# 2 PLTA layers (L_hop 4, gamma 0.5), FPS 1/8, 8 Sync Attention decoder blocks, TDGW,
# normals "Enc2"; L = L_rec + 1e-6 * L_kl; AdamW lr 2e-4, linear warmup + cosine.
# Where the paper and the conference code differ, the defaults are what learned best on
# held-out data (issue 9, bench/vae_learning_bench.py): tokens n = min(N, max(512, N/8))
# (the paper's 1/8 alone: min_tokens 0), L_rec = mean L2 distance per vertex and a KL
# averaged over channels (the paper's text: rec_loss mse, kl_reduction sum).
# Gradient clipping: trainer.gradient_clip_val (conf/trainer/default.yaml, 1.0).
_target_: amm_lightning.modules.vae_module.VAELitModule

net:
  _target_: amm_lightning.models.dymesh_vae.DyMeshVAEFlex
  preset: paper            # width 256, 8 heads, 8 decoder blocks, mlp ratio 4
  latent_dim: 32
  v0_bands: 8
  traj_bands: 10
  traj_freq: 1.0           # base frequency of the trajectory bands: sin/cos(traj_freq 2^k pi x) (paper: 1)
  chunking: chunk          # (a) Flex: 24-frame chunks, stride 16
  tdgw: true               # (d)
  normal_mode: enc2        # (c)
  neighbourhood: plta      # (b)
  plta_layers: 2
  l_hop: 4
  gamma: 0.5
  gamma_learnable: false
  fps_ratio: 0.125
  min_tokens: 512          # token floor: n = min(N, max(min_tokens, round(fps_ratio * N)))
  global_affine: false     # paper: off; true adds one affine map per frame (models/dymesh_vae.py)
  mls_head: false          # paper: off; true adds token offsets moved to the vertices by moving least squares
  mls_neighbours: 12
  chunk_role: false        # paper: off; true tells the decoder the first chunk from later ones, frame 0 = rest
  logvar_init: 0.0         # bias of the posterior's log-variance at init (0: unit noise, as PyTorch inits)
  # additions to the paper's equations, each a switch (false = the paper's form; docs/DESIGN-CHOICES.md lists them)
  plta_mlp: true           # MLP after each PLTA attention (paper: attention + residual only)
  dec_cross_residual: true # residual around the decoder's final cross-attention
  kl_head_norm: true       # LayerNorm before the KL head (mu, log sigma)
  v0_latent_norm: true     # LayerNorm before the vertex-latent head
  out_head_norm: true      # LayerNorm before the output head
  grad_checkpoint: false

optimizer:
  _target_: torch.optim.AdamW
  _partial_: true
  lr: 2.0e-4
  betas: [0.9, 0.999]
  weight_decay: 0.01

scheduler:
  _target_: amm_lightning.modules.optim.warmup_cosine
  _partial_: true
  warmup_steps: 1000
  total_steps: null        # null: the trainer's step budget (trainer.max_steps)
  min_lr_ratio: 0.1
  cycle_steps: null        # e.g. ${data.steps_per_stage}: warmup + cosine again every curriculum stage

kl_weight: 1.0e-6
rec_loss: l2               # l2: mean ||pred - gt|| per vertex-frame (conference code) | mse (paper text)
edge_weight: 0.0           # paper: 0; > 0 adds the 1-ring edge-vector error (modules/losses.edge_loss)
kl_reduction: mean         # mean: over channels and positions (conference code) | sum: over channels
ema_decay: 0.999           # null or 0 turns EMA off
ema_start_step: 1000       # the EMA follows the weights until the warmup is over
ema_eval: true             # validate/test (and the latent statistics pass) with EMA weights
no_decay_1d: true          # no weight decay on norm gains, biases and hop gammas
compile: false
rho_taus: [2, 5, 10]
val_frame_counts: [16, 32, 48, 64]
preview_every_n_val: 1     # GT | reconstruction video + contact sheet to TensorBoard/wandb every n-th validation; null: never
preview_size: 128          # pixels per panel (at most preview_frames evenly spaced frames)
preview_frames: 16
