"""How much of each token's rest position does the VAE's shape latent V0^n carry? (the reason for
the SGTT's ``token_pos_bands``). Ridge regression from V0^n to the token's FPS vertex, fitted on
four fifths of the tokens, R^2 per axis on the rest; linear and quadratic features.

    python bench/probe_shape_positions.py --bundle exports/vae_tiny --shards data/demo/DM_4096v_16f_train
"""

from __future__ import annotations

import argparse
import glob
import os

import torch


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bundle", required=True, help="VAE bundle")
    p.add_argument("--shards", required=True, help="a mesh subset folder (its *.tar)")
    p.add_argument("--batches", type=int, default=30)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()
    from torch.utils.data import DataLoader

    from amm_lightning.bundles.frozen_vae import load_frozen_vae
    from amm_lightning.data.datamodule import DEFAULT_VERTEX_BUCKETS
    from amm_lightning.data.pipeline import MeshStream, StreamSpec
    from amm_lightning.models.vae_batch import encode_mesh_batch

    torch.set_num_threads(args.threads)
    vae = load_frozen_vae(args.bundle, "cpu")
    urls = sorted(glob.glob(os.path.join(args.shards, "*.tar")))
    if not urls:
        raise SystemExit(f"{args.shards}: no *.tar shards")
    stream = MeshStream(StreamSpec(urls=urls, frames=1 << 20, vertex_buckets=DEFAULT_VERTEX_BUCKETS, batch_size=8,
                                   train=False, compute_normals=True, normalise="rest", clip_start_only=True))
    X, Y = [], []
    with torch.no_grad():
        for i, batch in enumerate(DataLoader(stream, batch_size=None)):
            lat = encode_mesh_batch(vae.net, batch)
            tok = lat["token_mask"]
            X.append(lat["shape_latent"][tok].double())
            Y.append(lat["token_pos"][tok].double())
            if i + 1 >= args.batches:
                break
    X, Y = torch.cat(X), torch.cat(Y)
    n = X.shape[0]
    perm = torch.randperm(n, generator=torch.Generator().manual_seed(0))
    tr, te = perm[: n * 4 // 5], perm[n * 4 // 5:]

    def r2(F: torch.Tensor) -> list[float]:
        F = torch.cat([F, torch.ones(n, 1, dtype=F.dtype)], 1)
        A = F[tr]
        W = torch.linalg.solve(A.T @ A + 1e-3 * torch.eye(A.shape[1], dtype=A.dtype), A.T @ Y[tr])
        res = Y[te] - F[te] @ W
        return (1 - res.square().mean(0) / Y[te].var(0)).tolist()

    quad = torch.cat([X, (X[:, :, None] * X[:, None, :]).flatten(1)], 1)
    print(f"{n} tokens, position std {[round(v, 3) for v in Y.std(0).tolist()]}")
    print("R^2 x / y / z, linear:   ", " / ".join(f"{v:.3f}" for v in r2(X)))
    print("R^2 x / y / z, quadratic:", " / ".join(f"{v:.3f}" for v in r2(quad)))


if __name__ == "__main__":
    main()
