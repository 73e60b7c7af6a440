# demo_mix with the 32-frame subset listed twice (drawn twice as often): its later chunks were a
# quarter of all training chunks and the weak part of every 32-frame reconstruction. For the VAE
# alone it learns better (ladder, 800 steps, seed 42: 32-frame rungs 0.29 -> 0.17 x static,
# 16-frame ones 0.10 -> 0.11; seed 7 the same). The demo's SGTT on its latents scored 14 / 11 of 72
# against 23 / 21, within the SGTT's own seed spread (12 / 72 on the default latents at seed 1); the
# demo keeps demo_mix until its wall time with this mix is measured (docs/BENCHMARKS.md).
# Use: +experiment=vae_demo data=demo_mix32
defaults:
  - demo_mix
  - _self_
stages:
  - {name: 16-32f, frames: 32, train: [DM_4096v_16f_train, DM_4096v_32f_train, DM_4096v_32f_train],
     val: DM_4096v_16f_val, test: DM_4096v_16f_test}
