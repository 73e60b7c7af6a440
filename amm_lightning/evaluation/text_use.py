"""Does the SGTT use its text at all? (issue 18: which stage limits text following)

The rectified-flow loss of latents the SGTT did not train on (a latent subset such as
DM_4096v_16f_val, written by encode_latents) at fixed t with seeded noise, three times:
with the sample's own caption, with a caption of ANOTHER motion word (same noise), and with
the null condition. A network that ignores the text gives three equal losses; one that reads
it gives own < other word. Only procedural clips count (their caption names their word,
data_prep.synthetic.CAPTIONS); other samples are skipped.

    from amm_lightning.evaluation.text_use import text_use
    text_use(load_sgtt_bundle("exports/sgtt_tiny"), "data/latents/demo/DM_4096v_16f_val")
"""

from __future__ import annotations

import glob
import os
from collections import defaultdict

import numpy as np

from data_prep.synthetic import CAPTIONS, MESH_OBJECT_NAMES, OBJECT_NAMES

TIMESTEPS = (0.3, 0.6, 0.9)


def caption_words() -> dict[str, str]:
    """Every procedural caption (lower case) -> its motion word."""
    objs = {o for names in OBJECT_NAMES.values() for o in names} | set(MESH_OBJECT_NAMES)
    return {t.format(obj=o).lower(): w for w, temps in CAPTIONS.items() for t in temps for o in objs}


def read_latent_samples(folder: str, limit: int) -> list:
    """Up to ``limit`` LatentSamples with cached text of a latent subset folder, in file order."""
    from amm_lightning.data.latent_shards import decode_latent_sample
    from amm_lightning.data.tar_reader import iter_regular_members

    shards = sorted(glob.glob(os.path.join(folder, "*.tar")))
    if not shards:
        raise FileNotFoundError(f"{folder}: no latent shards (*.tar); write them with amm_lightning.encode_latents")
    out = []
    for url in shards:
        groups: dict[str, dict] = defaultdict(dict)
        with open(url, "rb") as f:
            for name, data in iter_regular_members(f):
                key, _, ext = name.partition(".")
                groups[key][ext] = data
        for key, raw in groups.items():
            s = decode_latent_sample({**raw, "__key__": key, "__url__": url})
            if s.text is not None:
                out.append(s)
            if len(out) >= limit:
                return out
    return out


def standardised_inputs(sample, stats: dict, device: str = "cpu"):
    """A LatentSample as the SGTT sees it: (z (1, C, n, D), shape latent (1, n, D), both standardised
    with ``stats`` (bundle.latent_stats), token positions (1, n, 3) or None)."""
    import torch

    def stat(name):
        return (torch.as_tensor(np.asarray(stats[name]["mean"], np.float32), device=device),
                torch.as_tensor(np.asarray(stats[name]["std"], np.float32), device=device))

    (m_t, s_t), (m_v, s_v) = stat("traj"), stat("vertex")
    z = (torch.as_tensor(sample.mu, device=device)[None] - m_t) / s_t
    shape = (torch.as_tensor(sample.shape_latent, device=device)[None] - m_v) / s_v
    pos = None if sample.token_pos is None else torch.as_tensor(sample.token_pos, device=device)[None]
    return z, shape, pos


def text_use(bundle, folder: str, max_samples: int = 64, timesteps=TIMESTEPS, seed: int = 0,
             device: str = "cpu") -> dict:
    """{"samples": k, "loss": {t: {"own", "other_word", "null"}}, "mean": {...}} (see module doc)."""
    import torch

    words = caption_words()
    samples = [s for s in read_latent_samples(folder, 4 * max_samples) if s.caption.lower() in words][:max_samples]
    if len({words[s.caption.lower()] for s in samples}) < 2:
        raise ValueError(f"{folder}: needs procedural samples of at least 2 motion words with cached text "
                         f"(found {len(samples)} sample(s) of {len({words[s.caption.lower()] for s in samples})})")
    net, stats = bundle.sgtt.eval(), bundle.latent_stats
    enc = bundle.text_encoder(device)
    null = enc.null(1)
    null_tokens, null_mask = null.tokens.float().to(device), null.mask.bool().to(device)

    rng, g = np.random.default_rng(seed), torch.Generator().manual_seed(seed)
    by_word = defaultdict(list)
    for i, s in enumerate(samples):
        by_word[words[s.caption.lower()]].append(i)
    losses: dict[float, dict[str, list[float]]] = {t: defaultdict(list) for t in timesteps}
    for i, s in enumerate(samples):
        own_word = words[s.caption.lower()]
        others = [j for w, idx in by_word.items() if w != own_word for j in idx]
        if not others:
            continue
        other = samples[others[int(rng.integers(len(others)))]]
        z, shape, pos = standardised_inputs(s, stats, device)  # (1, C, n, D), (1, n, D), (1, n, 3) | None
        texts = {"own": (torch.as_tensor(s.text, device=device)[None], None),
                 "other_word": (torch.as_tensor(other.text, device=device)[None], None),
                 "null": (null_tokens, null_mask)}
        for t in timesteps:
            eps = torch.randn(z.shape, generator=g).to(device)
            tt = torch.full((1,), float(t), device=device)
            z_t, target = (1 - tt) * z + tt * eps, z - eps  # flow/: t = 1 noise, v = Z - eps
            with torch.no_grad():
                for name, (tokens, mask) in texts.items():
                    v = net(z_t, tt, shape, tokens.float(), text_mask=mask, token_pos=pos)
                    losses[t][name].append(float((v - target).square().mean()))
    table = {t: {k: float(np.mean(v)) for k, v in d.items()} for t, d in losses.items()}
    mean = {k: float(np.mean([table[t][k] for t in timesteps])) for k in ("own", "other_word", "null")}
    return {"folder": str(folder), "samples": len(samples), "loss": table, "mean": mean}


def text_use_or_skip(bundle, folder: str, **kw) -> dict:
    """``text_use``, or {"skipped": why} where the folder cannot say (a diagnostic: the benchmark
    stands without it)."""
    try:
        return text_use(bundle, folder, **kw)
    except (ValueError, FileNotFoundError) as e:
        return {"skipped": " ".join(str(e).split())}


def format_text_use(r: dict) -> str:
    if "skipped" in r:
        return f"text use: not measured ({r['skipped']})"
    m = r["mean"]
    gap = (m["other_word"] - m["own"]) / max(m["own"], 1e-12)
    return (f"text use (flow loss on {r['samples']} held-out latents, t = "
            f"{', '.join(f'{t:g}' for t in r['loss'])}): own caption {m['own']:.4f}, another word's "
            f"{m['other_word']:.4f} (+{100 * gap:.1f}%), null {m['null']:.4f}"
            + ("  <- the text is not used" if gap < 0.01 else ""))
