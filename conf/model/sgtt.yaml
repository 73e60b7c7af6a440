# SGTT rectified-flow generator at paper size (Sec. "Shape-Guided Text-to-Trajectory Model",
# "Implementation Details"): 12 blocks, width 512, 8 heads; text from the frozen MiniLM
# encoder (77 x 384); logit-tan timesteps, CFG dropout 0.1; AdamW lr 2e-4, warmup + cosine.
# Trains on the latents of a frozen DyMeshVAE-Flex bundle (model.vae_bundle), normalised with
# the bundle's latent statistics. Gradient clipping: trainer.gradient_clip_val (1.0).
_target_: amm_lightning.modules.sgtt_module.SGTTLitModule

net:
  _target_: amm_lightning.models.sgtt.SGTT
  latent_dim: 32
  width: 512
  depth: 12
  heads: 8
  text_dim: 384            # = the text encoder's width (minilm 384, CLIP ViT-L 768)
  mlp_ratio: 4.0
  shape_guidance: both     # V0^n at the input and in every block's modulation
  grad_checkpoint: false
  text_pooled: false       # paper: off; true adds the pooled text to every modulation (SD3; models/sgtt.py)
  text_tokens: true        # paper: on (the joint attention sees the text states); false: the pooled text alone
  text_pool: layernorm     # what the pooled path averages: layernorm (per-token LayerNorm) | sentence (L2-normalised raw mean)
  pool_head: mlp           # the pooled path's map to the width: mlp | linear (export writes linear after a text read-out, below)
  token_pos_bands: 0       # paper: 0 (V0^n alone); > 0 adds each token's rest position as Fourier features (models/sgtt.py)

# exported VAE bundle (python -m amm_lightning.export ...); its hash is recorded and checked
vae_bundle: ${paths.export_dir}/vae_curriculum
text_encoder:
  name: minilm             # minilm | clip_local (+ path: folder) | precomputed
cfg_dropout: 0.1
text_noise: 0.0          # training: caption states + this x RMS x N(0,1) (conditioning augmentation; paper: none)
# export replaces the pooled text MLP by its ridge-linear read-out over the training captions (collected in
# training, at most text_readout_bank of them; models/text_readout.py). null: off, the network as trained
text_readout_ridge: null
text_readout_bank: 8192
timestep_schedule: logit_tan
latent_sample: posterior   # Z = mu + sigma * eps (what the latent statistics describe); "mean": Z = mu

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
  total_steps: null        # null: trainer.max_steps
  min_lr_ratio: 0.1
  cycle_steps: null

ema_decay: 0.999
ema_start_step: 1000
ema_eval: true
no_decay_1d: true
compile: false

# validation: flow loss at these fixed t (Z = mu, noise seeded from the sample keys)
val_timesteps: [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9]
val_seed: 1234
# periodic sampling run: AMD of animate() results vs the VAE decoding of the data latents
sample_every_n_val: 1
sample_num: 2
sample_steps: 16
# also the exported bundle's default sampling (amm-sample, Animator, the benchmark)
sample_guidance: 3.0
sample_guidance_max_t: 1.0  # guidance only for t <= this (t = 1: noise; 1 = every step, the paper; flow/cfg.py)
sample_rigidity: 0.0  # the bundle's default ARAP projection of each decoded animation (amm_lightning/arap.py; 0: none, the paper)
sample_sampler: euler
