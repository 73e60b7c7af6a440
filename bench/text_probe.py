"""Is the text encoder the limit on paraphrased prompts? A linear classifier (softmax regression)
from the encoder's pooled states of the procedural training captions to their motion words, read
on the benchmark's paraphrases (amm_lightning.benchmark.PARAPHRASES, 8 objects x 9 words), next
to the nearest-training-caption reading the benchmark prints. Pooled = masked mean of the token
states, as is or per-token LayerNormed first (what the SGTT's pooled path averages), optionally
L2-normalised. Also a vote over each prompt's k nearest training captions (cosine of the pooled
states; k = 1 is the nearest caption): what reading a prompt as its training captions would reach.

    python bench/text_probe.py [--encoder minilm] [--prompt-set check]
"""

from __future__ import annotations

import argparse

import torch
import torch.nn.functional as F


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--encoder", default="minilm")
    p.add_argument("--steps", type=int, default=500)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--prompt-set", default="paraphrases", help="the benchmark's PROMPT_SETS key")
    args = p.parse_args()
    from amm_lightning.benchmark import prompt_for
    from amm_lightning.evaluation.text_use import caption_words
    from amm_lightning.models.text_encoder import build_text_encoder
    from data_prep.synthetic import MOTIONS

    torch.set_num_threads(args.threads)
    enc = build_text_encoder(args.encoder)
    word_index = {w: i for i, w in enumerate(MOTIONS)}
    caps = sorted((c, word_index[w]) for c, w in caption_words().items())  # every procedural caption, lower case
    held = ["alien", "ball", "cube", "tube", "ring", "figure", "arm", "flag"]
    paras = [(prompt_for(w, o, prompt_set=args.prompt_set), i) for i, w in enumerate(MOTIONS) for o in held]
    y, yp = torch.tensor([i for _, i in caps]), torch.tensor([i for _, i in paras])

    def pooled(texts: list[str], layer_norm: bool) -> torch.Tensor:
        with torch.no_grad():
            st = enc(texts)
        x, m = st.tokens.float(), st.mask[..., None].float()
        if layer_norm:
            x = F.layer_norm(x, x.shape[-1:])
        return (x * m).sum(1) / m.sum(1).clamp(min=1)

    print(f"{len(caps)} training captions, {len(paras)} paraphrases, {len(MOTIONS)} words")
    for layer_norm in (False, True):
        xc, xp = pooled([c for c, _ in caps], layer_norm), pooled([q for q, _ in paras], layer_norm)
        for l2 in (False, True):
            a, b = (F.normalize(xc, dim=-1), F.normalize(xp, dim=-1)) if l2 else (xc, xp)
            torch.manual_seed(0)
            lin = torch.nn.Linear(a.shape[1], len(MOTIONS))
            opt = torch.optim.AdamW(lin.parameters(), lr=1e-2, weight_decay=1e-2)
            for _ in range(args.steps):
                loss = F.cross_entropy(lin(a), y)
                opt.zero_grad()
                loss.backward()
                opt.step()
            with torch.no_grad():
                pred = lin(b).argmax(1)
                near = y[(F.normalize(b, dim=-1) @ F.normalize(a, dim=-1).T).argmax(1)]
            print(f"layer_norm {layer_norm!s:5} l2 {l2!s:5}: linear probe {float((pred == yp).float().mean()):.3f} "
                  f"({per_word(pred, yp)}); nearest caption {float((near == yp).float().mean()):.3f}")
        sim = F.normalize(xp, dim=-1) @ F.normalize(xc, dim=-1).T  # (prompts, captions)
        for k in (1, 5, 20):
            top = sim.topk(k, dim=1)
            weights = torch.softmax(top.values / 0.05, 1)  # (prompts, k): the nearest count most
            votes = torch.zeros(len(paras), len(MOTIONS)).scatter_add_(1, y[top.indices], weights)
            pred = votes.argmax(1)
            print(f"layer_norm {layer_norm!s:5}: vote of the {k:2d} nearest captions "
                  f"{float((pred == yp).float().mean()):.3f} ({per_word(pred, yp)})")


def per_word(pred: torch.Tensor, truth: torch.Tensor) -> str:
    from data_prep.synthetic import MOTIONS
    return " ".join(f"{w} {int(((pred == truth) & (truth == i)).sum())}" for i, w in enumerate(MOTIONS))


if __name__ == "__main__":
    main()
