# @package _global_
# The VAE that `make demo` trains (issue 17, bench/vae_recipe_bench.py): vae_tiny plus what
# learned best on meshes it never saw within the demo's CPU budget. Each line is one override
# away from the paper's recipe (vae_tiny keeps it):
#   data=demo_mix32 .......... 16- and 32-frame windows in one stage (later chunks are trained too),
#                              the 32-frame ones drawn twice as often (conf/data/demo_mix32.yaml:
#                              32-frame ladder rungs 0.29 -> 0.17 x static over two seeds;
#                              data=demo_mix for the plain mix)
#   data.motion_augment ...... a random rigid motion on half the clips (data/augment.py)
#   data.heading_augment ..... every clip turned to a random heading about +y: the demo's procedural
#                              clips are written in their shapes' own frame (data_prep
#                              --synthetic-orientation fixed, for the generator); the VAE sees
#                              every heading, as it did when data_prep turned the clips
#   model.net.traj_bands ..... 2 Fourier bands for the chunk trajectories (paper: 10; the high
#                              bands are hash-like for small motions: a tiny model on little data
#                              fits them instead of the motion; 800-step ladder 0.29-0.42 x static
#                              at 2 bands over two seeds, 0.43 at 4, 0.51 at 10, 0.45 at 0)
#   model.net.mls_head ....... token offsets moved to the vertices by moving least squares
#                              (models/mls.py: exact for any affine motion; the paper's soft
#                              attention blend of offsets shrinks a turn): 800 steps, seed 42,
#                              test 0.30 -> 0.21 x static, ladder 0.29 -> 0.18, rho_abn^2 0.0067 -> 0.0022
#   model.net.logvar_init .... -6: the posterior starts narrow (std 0.05) instead of unit noise
#                              on unit-scale latents: with mls_head, test 0.21 -> 0.17, ladder 0.18 -> 0.15
#   model.net.chunk_role ..... the decoder knows the first chunk from later ones and frame 0 is the
#                              rest pose: without it a long clip returned to the rest pose at every
#                              chunk start (frames 16, 32, ...); 32-frame ladder 0.20 -> 0.18
#   model.edge_weight + ...... 16 x the 1-ring edge-vector error added to the loss (modules/losses.py;
#   model.net.traj_freq        paper: no such term) and the trajectory bands at a quarter of the paper's
#                              frequency (sin/cos(pi/4 x), sin/cos(pi/2 x): monotonic over the offsets'
#                              range [-1, 1], where sin(pi x) folds back past |x| = 0.5 and a half turn's
#                              later frames alias). Together, 800 steps, seed 42: test 0.15 -> 0.10 x static,
#                              ladder 0.14 -> 0.10, worst rung 0.36 -> 0.27, half turns' rho_abn^2
#                              0.023 -> 0.0025; each alone does a part (edge 16: 0.0115, freq 0.25: 0.0175)
defaults:
  - vae_tiny
  - override /data: demo_mix32
  - _self_

task_name: vae_demo
trainer:
  check_val_every_n_epoch: 4  # 4 validations in 800 steps, not 16: the demo's minutes go to training
data:
  motion_augment: 0.5
  heading_augment: 1.0
model:
  edge_weight: 16.0
  net:
    traj_freq: 0.25
    traj_bands: 2
    mls_head: true
    logvar_init: -6.0
    chunk_role: true
