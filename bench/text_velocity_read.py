"""How does the SGTT itself read a sentence? (issue 18: which stage limits paraphrases)

No sampling: on held-out latents (a latent subset folder written by encode_latents) at fixed
noise and t, the text's effect on the predicted velocity, d(text) = v(text) - v(null). Each
sentence is read as the word whose training captions' mean d it is nearest to (cosine), per
latent and t:
  - leave one template out: a training caption template against the means of the other
    templates (how the SGTT generalises across the phrasings it trained on);
  - the benchmark's paraphrases (amm_lightning.benchmark.PARAPHRASES) against the means of all
    templates (how it generalises to phrasings it never saw);
  - strength: the paraphrase's d projected on its own word's mean d (1 = as strong as a caption).
Captions and paraphrases use three object names each (training names / the benchmark's held-out ones).

    python bench/text_velocity_read.py --bundle exports/sgtt_tiny --latents data/latents/demo/DM_4096v_16f_val
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
import torch.nn.functional as F


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bundle", required=True)
    p.add_argument("--latents", required=True, help="a latent subset folder (held-out procedural clips)")
    p.add_argument("--samples", type=int, default=8)
    p.add_argument("--timesteps", type=float, nargs="+", default=[0.5, 0.8])
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()
    from amm_lightning.benchmark import PARAPHRASES
    from amm_lightning.bundles.sgtt import load_sgtt_bundle
    from amm_lightning.evaluation.text_use import caption_words, read_latent_samples, standardised_inputs
    from data_prep.synthetic import CAPTIONS, MOTIONS

    torch.set_num_threads(args.threads)
    bundle = load_sgtt_bundle(args.bundle)
    net, stats, enc = bundle.sgtt.eval(), bundle.latent_stats, bundle.text_encoder("cpu")
    words = caption_words()
    samples = [s for s in read_latent_samples(args.latents, 50 * args.samples)
               if s.caption.lower() in words][:args.samples]
    if not samples:
        raise SystemExit(f"{args.latents}: no procedural latents with cached text")
    train_objs, held_objs = ["cylinder", "box", "figure"], ["alien", "ball", "flag"]
    # sentences: (word index, template index or -1 for the paraphrase, text)
    sents = [(i, k, t.format(obj=o)) for i, w in enumerate(MOTIONS) for k, t in enumerate(CAPTIONS[w])
             for o in train_objs]
    sents += [(i, -1, PARAPHRASES[w].format(obj=o)) for i, w in enumerate(MOTIONS) for o in held_objs]
    with torch.no_grad():
        st = enc([s for _, _, s in sents])
        null = enc.null(1)
    word = torch.tensor([i for i, _, _ in sents])
    tmpl = torch.tensor([k for _, k, _ in sents])

    g = torch.Generator().manual_seed(0)
    loto, para, strength = [], np.zeros((len(MOTIONS), len(MOTIONS)), int), []
    for s in samples:
        z, shape, pos = standardised_inputs(s, stats)  # (1, C, n, 32), (1, n, 32), (1, n, 3) | None
        for t in args.timesteps:
            eps = torch.randn(z.shape, generator=g)
            tt = torch.full((1,), float(t))
            z_t = (1 - tt) * z + tt * eps

            def velocity(tokens, mask):
                B = tokens.shape[0]
                with torch.no_grad():
                    return net(z_t.expand(B, -1, -1, -1), tt.expand(B), shape.expand(B, -1, -1), tokens.float(),
                               text_mask=mask.bool(), token_pos=None if pos is None else pos.expand(B, -1, -1))

            d = (velocity(st.tokens, st.mask) - velocity(null.tokens, null.mask)).flatten(1)  # (S, C*n*32)
            cap = tmpl >= 0

            def means(keep):
                return torch.stack([d[keep & (word == i)].mean(0) for i in range(len(MOTIONS))])  # (9, F)

            for i, w in enumerate(MOTIONS):
                for k in range(len(CAPTIONS[w])):
                    rows = (word == i) & (tmpl == k)
                    sim = F.normalize(d[rows], dim=1) @ F.normalize(means(cap & ~rows), dim=1).T
                    loto += sim.argmax(1).eq(i).tolist()
            mu = means(cap)
            sim = F.normalize(d[~cap], dim=1) @ F.normalize(mu, dim=1).T
            for r, c in zip(word[~cap].tolist(), sim.argmax(1).tolist()):
                para[r, c] += 1
            own = mu[word[~cap]]
            strength += ((d[~cap] * own).sum(1) / own.square().sum(1)).tolist()
    print(f"{len(samples)} latents x {len(args.timesteps)} timesteps; words {', '.join(MOTIONS)}")
    print(f"leave one template out: {np.mean(loto):.3f}")
    print(f"paraphrases: {para.trace() / para.sum():.3f}  (per word: "
          + ", ".join(f"{w} {para[i, i] / para[i].sum():.2f}" for i, w in enumerate(MOTIONS)) + ")")
    print(f"paraphrase strength on its own word's direction: {np.mean(strength):.3f} (a caption: 1)")
    print("paraphrase confusion (rows: word, columns: read as):")
    print("       " + " ".join(f"{w[:5]:>5}" for w in MOTIONS))
    for i, w in enumerate(MOTIONS):
        print(f"{w[:6]:>6} " + " ".join(f"{x:5d}" for x in para[i]))


if __name__ == "__main__":
    main()
