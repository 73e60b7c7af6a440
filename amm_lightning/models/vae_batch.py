"""The one place where a collated batch (docs/CONTRACTS.md "Batch") meets a VAE network.

Training (VAELitModule) and evaluation (amm-eval, the ladder) call ``run_vae``, latent
encoding (``encode_mesh_batch``: encode_latents and the SGTT module) calls ``net.encode`` with the same inputs: the
mapping from batch keys to network arguments, ``vae_inputs``, is written once. The network
must take the DyMeshVAEFlex forward signature

    net(vertices, vertex_mask, edge_index, normals=None, frame_mask=None,
        sample_posterior=True, faces=None, hop=None[, plan=None])

and may ignore the optional inputs (``encode`` takes the same, less
``sample_posterior``). ``plan`` (a topology plan the loader computed, batch
key "topology_plan") and ``hop`` (precomputed hop bands, batch key "hop") are passed only
when the batch carries them, so a net without those parameters works on batches without
those keys; a batch that carries them needs a net that accepts them.
"""

from __future__ import annotations

import torch
from torch import nn

# batch key -> forward keyword of the precomputed graph inputs (passed only when present)
PRECOMPUTED_INPUTS = {"topology_plan": "plan", "hop": "hop"}


def vae_inputs(batch: dict) -> tuple[tuple, dict]:
    """One batch -> ((vertices, vertex_mask, edge_index), keywords) for ``forward`` and
    ``encode``. ``faces`` always goes along so the net can compute normals when the batch
    has none; plan/hop only when the batch carries them."""
    kwargs = {"normals": batch.get("normals"), "frame_mask": batch["frame_mask"], "faces": batch.get("faces")}
    for key, name in PRECOMPUTED_INPUTS.items():
        if batch.get(key) is not None:
            kwargs[name] = batch[key]
    return (batch["vertices"], batch["vertex_mask"], batch["edge_index"]), kwargs


def run_vae(net: nn.Module, batch: dict, *, sample_posterior: bool = True):
    """``net`` on one batch -> its output (VAEOutput for DyMeshVAEFlex).

    sample_posterior: True draws z = mu + sigma * eps (training); False uses the
    posterior mean (a deterministic reconstruction: validation, test, export checks)."""
    args, kwargs = vae_inputs(batch)
    return net(*args, sample_posterior=sample_posterior, **kwargs)


@torch.no_grad()
def encode_mesh_batch(net: nn.Module, batch: dict) -> dict[str, torch.Tensor]:
    """Collated mesh batch (docs/CONTRACTS.md) -> the latent batch keys of collate_latents:
    shape_latent (B, n, D), mu / logvar (B, C, n, D), token_mask (B, n), chunk_mask (B, C),
    token_idx (B, n) (each token's FPS vertex) and token_pos (B, n, 3) (its rest position).
    Runs the encoder only (in fp32, whatever the surrounding autocast) on the inputs
    run_vae gives the full pass (vae_inputs)."""
    (vertices, *graph), kwargs = vae_inputs(batch)
    with torch.autocast(device_type=vertices.device.type, enabled=False):
        enc = net.encode(vertices.float(), *graph, **kwargs)
    tok = enc.shape.token_mask.bool()
    cm = enc.chunk_mask.bool()
    valid = (cm[:, :, None] & tok[:, None, :])[..., None]  # (B, C, n, 1)
    # padded token/chunk slots hold whatever the encoder made of padding: zero them, as the
    # latent collate does, so both paths give bit-identical batches
    return {
        "shape_latent": enc.shape.v0_latent.float() * tok[..., None],
        "mu": enc.mu.float() * valid,
        "logvar": enc.logvar.float() * valid,
        "token_mask": tok,
        "chunk_mask": cm,
        "token_idx": enc.shape.token_idx * tok,
        "token_pos": vertices[:, 0].float().gather(1, enc.shape.token_idx[..., None].expand(-1, -1, 3))
        * tok[..., None],
    }
