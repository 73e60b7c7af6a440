# demo_mix with the 32-frame subset listed twice (drawn twice as often), the demo VAE's data
# (+experiment=vae_demo): the later chunks were a quarter of all training chunks and the weak
# part of every 32-frame reconstruction. Ladder, 800 steps: 32-frame rungs 0.29 -> 0.17 x static
# (seed 42), 0.27 -> 0.16 (seed 7), 16-frame ones 0.10 -> 0.11. The demo's SGTT on its latents:
# 14, 13, 11 of 72 over three SGTT seeds against 23, 12, 11 on demo_mix's (its seed spread);
# docs/BENCHMARKS.md. The plain mix: +experiment=vae_demo data=demo_mix
defaults:
  - demo_mix
  - _self_
stages:
  - {name: 16-32f, frames: 32, train: [DM_4096v_16f_train, DM_4096v_32f_train, DM_4096v_32f_train],
     val: DM_4096v_16f_val, test: DM_4096v_16f_test}
