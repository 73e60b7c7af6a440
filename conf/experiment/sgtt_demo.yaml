# @package _global_
# The SGTT that `make demo` trains (issue 18): sgtt_tiny plus what made it follow the words
# within the demo's CPU budget. Each line is one override away from the paper's recipe
# (sgtt_tiny keeps it). Measured on the demo's latents (python -m amm_lightning.benchmark
# --latents ...: flow loss of held-out latents with the own caption vs another word's):
#   model.net.text_pooled .. the pooled text in every AdaLN modulation (SD3's MMDiT does this;
#                            the paper conditions through the joint attention only). 300 steps,
#                            batch 4, paper form: own 1.047 vs another word's 1.051 (the text
#                            is not used); pooled, batch 16: +26% at 300 steps, +80% at 1000
#   data.batch_size ......... 8 (sgtt_tiny: 4; 16 until 2026-12-25)
#   model.net.width ......... 128 (sgtt_tiny: 64). Width 128 at batch 8 costs what width 64 at batch 16
#                            did (417-435 s for 1000 steps); four SGTT seeds (42, 1, 7, 3) on the demo's
#                            latents: paraphrases 31 / 23 / 26 / 23 of 72 (width 64, batch 16: 22 / 21 /
#                            26 / 26), check set 16 / 15 / 18 / 19 (19 / 16 / 11 / 18), training phrasing
#                            61 / 56 / 60 / 54 (54 / 56 / 50 / 51), rho_abn^2 on the paraphrases 0.0062 /
#                            0.0045 / 0.0021 / 0.0038 (0.0047 / 0.0071 / 0.0041 / 0.0068)
#   data.clip_start_only .... only windows that start at frame 0 of their clip (motions from the
#                            rest pose, as a sampler animates a static mesh; the demo's latents are
#                            encoded that way too: encode_latents --clip-start-only). A window from
#                            mid-clip starts at any phase of its motion; the tiny flow averaged those
#                            modes into small torn motions. Same latents (demo_mix32 + edge/freq VAE),
#                            training shapes with training captions, 32 frames: 30 and 24 of 63 right
#                            at SGTT seeds 42 and 1 (all windows: 19, 19, 24 at seeds 42, 1, 2); the
#                            alien's "springs upward" lifts 28% / 37% (15% / 6%). Sway, bend, wave,
#                            flap still fail (their horizontal direction is free in the data)
#   trainer.max_steps ....... 1000
#   model.sample_guidance 5.0, model.sample_guidance_max_t 0.8 (also the bundle's default sampling):
#                            classifier-free guidance only for t <= 0.8 (none on the noisiest fifth
#                            of the steps), at scale 4 instead of the paper's 3 at every step. The
#                            demo bundle of 2026-12-18 on the benchmark, seeds 0 / 1: accuracy 21, 19
#                            of 72 (paper setting 20, 22), rho_abn^2 0.017, 0.020 (0.024, 0.028:
#                            fewer torn meshes), alien jump lift 20%, 14% (18%, 10%). Scale 4 rather
#                            than 5 (2026-12-24, ninth session; two demo-recipe bundles): paraphrases
#                            25 + 27 of 144 (5: 28 + 26), the second paraphrase set 20 + 14 (20 + 14),
#                            rho_abn^2 0.0033 / 0.0067 (0.0057 / 0.010), training shapes 49 + 51 of
#                            126 (51 + 52): a third less tearing at the same accuracy. Scale 5 again
#                            since the text read-out (2026-12-25, fourteenth session), whose paraphrases
#                            act at 0.6 of a caption's strength, and the ARAP projection keeps them whole:
#                            paraphrases 39 / 40 / 36 / 37 of 72 at seeds 42 / 1 / 7 / 3 (scale 4: 34 /
#                            32 / 33 / 35; seed 42 with the projection, the others without), 5 / 5 / 3 / 5
#                            words on >= 5 of 8 meshes (4 / 4 / 3 / 4); check set 17 / 20 (18 / 18) and
#                            training phrasing 60 / 60 (58 / 58) at seeds 42 / 1
#   model.net.token_pos_bands 4: each token's rest position (its FPS vertex) as Fourier features beside
#                            V0^n (models/sgtt.py; the paper conditions on V0^n alone, whose linear
#                            read-out explains ~78% of the position's variance). Same latents (fixed-
#                            heading clips, s6 VAE), SGTT seeds 42 / 1: training shapes + captions at 32
#                            frames 45 / 49 of 63 (without: 35 / 32; spin 6 of 7), at 16 frames 54 / 52
#                            (43 / 38); paraphrases 24 / 24 of 72 (28 / 20: the text limits those)
#   model.sample_rigidity 10 (the bundle's default sampling; validation samples are not projected):
#                            each decoded animation moved to the nearest locally rigid deformation of
#                            the input mesh (amm_lightning/arap.py; the paper has no such step). The
#                            SGTT's tokens each pick a slightly different motion, which the decoder shows
#                            as torn edges (the alien's spin). The demo bundle of 2026-12-25, benchmark,
#                            raw / rigidity 3 / 10: paraphrases 31 / 31 / 30 of 72 at rho_abn^2 0.0062 /
#                            0.0012 / 0.0003 (SIR 0.0019 / 0.0020 / 0.0020, ground truth 0.0022);
#                            training phrasing 61 / 59 / 58 at rho_abn^2 0.020 / 0.0029 / 0.0008. The
#                            spin's sheet is whole; a pulse (a swelling) comes out smaller
#   model.text_readout_ridge 0.1: export replaces the pooled text MLP by its ridge-linear read-out over the
#                            training captions (models/text_readout.py; the paper has no pooled path). The
#                            MLP answers along directions the few training captions never varied in, where a
#                            paraphrase and the null text differ from them; the read-out shrinks those, and
#                            guidance then pushes from near the captions' mean. Four demo-recipe SGTTs (seeds
#                            42, 1, 7, 3), benchmark without the projection, MLP -> read-out: paraphrases
#                            31 / 23 / 26 / 23 -> 36 / 32 / 33 / 35 of 72, check set 68 -> 72 of 288, training
#                            phrasing 231 -> 238 of 288 (docs/BENCHMARKS.md, fourteenth session)
#                            Export also calibrates the read-out (amm-export --no-text-calibration: not):
#                            a prompt's pooled embedding is moved out to the training captions' mean
#                            distance from their mean output (models/text_readout.py). Five seeds,
#                            guidance 5, rigidity 10: paraphrases 187 -> 207 of 360 (seed 42: 39 -> 44,
#                            5 -> 7 words), check set 88 -> 79 (fifteenth session)
#   trainer.check_val_every_n_epoch 5: a validation (10 batches of flow losses + one sampled
#                            animation) every 250 steps instead of 50: 20 of them took ~160 s
#                            of the demo's 15 minutes (the last one still runs: FinalValidation)
defaults:
  - sgtt_tiny
  - _self_

task_name: sgtt_demo
data:
  batch_size: 8
  clip_start_only: true
model:
  net:
    width: 128
    text_pooled: true
    token_pos_bands: 4
  sample_guidance: 5.0
  sample_guidance_max_t: 0.8
  sample_rigidity: 10.0
  text_readout_ridge: 0.1
trainer:
  max_steps: 1000
  check_val_every_n_epoch: 5
