"""Static mesh + text prompts -> animated vertices, in the input mesh's own coordinates
(paper Sec. "Diffusion Pipeline", inference). The one animation function that the sampling
CLI, evaluation and the SGTT module's periodic sampling runs call.

    vertices (N, 3), faces (M, 3) --normalise as data_prep (centre = centroid, scale = 2 max |v - c|)
      -> DyMeshVAE-Flex encode_shape -> V0^n (1, n, 32), normalised with the "vertex" statistics
      -> noise (P*S, C, n, 32), C = ceil(T / 16), seeded on the CPU
      -> ODE from t = 1 to 0 with SGTT + classifier-free guidance (cond and null in one call)
      -> de-normalise with the "traj" statistics -> decode each sample -> (T, N, 3) relative
      -> add the rest pose, map back: v * scale + centre

Any number of chunks works (48 frames = 3 chunks), also ones training never saw: the flow
and SGTT are chunk-count agnostic (RoPE over the chunk index). With ``anchor_first_frame``
(default) the decoded trajectory is shifted so that frame 0 is exactly the rest pose: a
trajectory is relative to frame 0 by definition, and the decoder's frame-0 output is only
approximately 0.
"""

from __future__ import annotations

from typing import Any, Callable, Sequence

import numpy as np
import torch

from amm_lightning.flow import guided_velocity, sample_noise, sample_ode
from amm_lightning.geometry import one_ring_edges, rest_pose_frame
from amm_lightning.sampling import DEFAULT_GUIDANCE, DEFAULT_GUIDANCE_MAX_T


class NonFiniteError(ValueError):
    """A network produced NaN/Inf while animating; one line naming the stage."""


def _as_stats(latent_stats: dict) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
    """{"vertex": {mean, std}, "traj": {mean, std}} as lists (latent_stats.json) or tensors."""
    out = {}
    for name in ("vertex", "traj"):
        if name not in (latent_stats or {}):
            raise ValueError(f"latent_stats lacks {name!r} (the VAE bundle's latent_stats.json)")
        entry = latent_stats[name]
        mean = torch.as_tensor(entry["mean"], dtype=torch.float32)
        std = torch.as_tensor(entry["std"], dtype=torch.float32)
        if not (torch.isfinite(std).all() and (std > 0).all()):
            raise ValueError(f"latent_stats[{name!r}].std must be positive and finite")
        out[name] = (mean, std)
    return out


def normalise_rest(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """As data_prep.process.normalise for one frame: (normalised (N, 3), center (3,), scale)."""
    v = np.asarray(vertices, dtype=np.float64)
    center, scale = rest_pose_frame(v)
    if not scale > 0:
        raise ValueError("mesh has zero extent (all vertices coincide)")
    return ((v - center) / scale).astype(np.float32), center, scale


def _check_mesh(vertices, faces) -> tuple[np.ndarray, np.ndarray]:
    v = vertices.detach().cpu().numpy() if torch.is_tensor(vertices) else np.asarray(vertices)
    f = faces.detach().cpu().numpy() if torch.is_tensor(faces) else np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] < 3:
        raise ValueError(f"vertices must be (N >= 3, 3), got {v.shape}")
    if not np.isfinite(v).all():
        raise ValueError("vertices contain NaN or Inf")
    if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] < 1:
        raise ValueError(f"faces must be (M >= 1, 3), got {f.shape}")
    f = f.astype(np.int64)
    if f.min() < 0 or f.max() >= v.shape[0]:
        raise ValueError(f"face index out of range [0, {v.shape[0]})")
    return v, f


@torch.no_grad()
def mesh_latents(vae, vertices, faces, device="cpu"):
    """Rest pose (N, 3) (already normalised) -> (ShapeEncoding of batch 1 with v0_latent,
    the mesh batch dict it was computed from)."""
    v = torch.as_tensor(np.asarray(vertices.cpu() if torch.is_tensor(vertices) else vertices),
                        dtype=torch.float32, device=device)[None]  # (1, N, 3)
    f = torch.as_tensor(np.asarray(faces.cpu() if torch.is_tensor(faces) else faces), dtype=torch.int64)
    N = v.shape[1]
    edges = torch.as_tensor(one_ring_edges(f.numpy(), N), dtype=torch.int64, device=device)
    batch = {"v0": v, "vertex_mask": torch.ones(1, N, dtype=torch.bool, device=device),
             "edge_index": edges, "faces": f.to(device)[None]}
    with torch.autocast(device_type=torch.device(device).type, enabled=False):
        shape = vae.encode_shape(v, batch["vertex_mask"], edges, None, batch["faces"])
    return shape, batch


def _check_request(prompts, num_frames, num_samples) -> tuple[list[str], int, int]:
    """-> (prompts as a list, num_frames, num_samples) as ints; ValueError for a bad one."""
    if isinstance(prompts, str):
        prompts = [prompts]
    prompts = list(prompts)
    if not prompts:
        raise ValueError("animate needs at least one prompt")
    for p in prompts:
        if not isinstance(p, str) or not p.strip():
            raise ValueError(f"prompt {p!r} is empty")
    if isinstance(num_frames, bool) or int(num_frames) != num_frames or int(num_frames) < 1:
        raise ValueError(f"num_frames must be a whole number >= 1, got {num_frames!r}")
    if int(num_samples) < 1:
        raise ValueError(f"num_samples must be >= 1, got {num_samples}")
    return prompts, int(num_frames), int(num_samples)


def resolve_text_calibration(sgtt, requested: bool | None) -> bool:
    """Whether sampling calibrates the prompts' pooled text: None -> whether the SGTT has the calibration
    (pool_calibration, an exported read-out); False -> no; True -> yes, ValueError if it has none."""
    has = bool(getattr(getattr(sgtt, "cfg", None), "pool_calibration", False))
    if requested and not has:
        raise ValueError("text_calibration=True needs an SGTT with the read-out's calibration (pool_calibration; "
                         "export with the text read-out)")
    return has if requested is None else bool(requested)


@torch.no_grad()
def animate(vae, sgtt, text_encoder, vertices, faces, prompts: str | Sequence[str], num_frames: int, *,
            latent_stats: dict, steps: int = 64, guidance: float = DEFAULT_GUIDANCE,
            guidance_max_t: float = DEFAULT_GUIDANCE_MAX_T,
            sampler: str = "euler", seed: int = 0, num_samples: int = 1, device: Any = "cpu",
            anchor_first_frame: bool = True, rigidity: float = 0.0,
            generator: torch.Generator | None = None, callback: Callable | None = None,
            decode_callback: Callable | None = None, check_finite: bool = False,
            text_calibration: bool | None = None) -> torch.Tensor:
    """Animate one mesh with each prompt ``num_samples`` times.

    vertices (N, 3), faces (M, 3): arrays or tensors in the mesh's own coordinates (welded).
    Returns float32 (len(prompts) * num_samples, num_frames, N, 3) on the CPU, prompt-major
    (all samples of prompt 0 first), in the input's coordinates. Deterministic for a seed
    (or for a CPU ``generator``, which replaces the seed). ``callback(step, steps, t, x)``
    after each ODE step (x: the latents, normalised); ``decode_callback(i, total)`` after
    each decoded sample. ``check_finite``: NonFiniteError when the networks produce NaN/Inf
    (checked after the shape encoding, after the first ODE step, and after each decode; off
    for the training runs' periodic sampling, whose metrics then show NaN). ``guidance_max_t``:
    classifier-free guidance only where t <= it (flow/cfg.py; 1 = every step, the paper).
    ``rigidity`` > 0: each decoded animation moved to the nearest locally rigid deformation of the
    rest mesh (amm_lightning/arap.py; 0 = the decoder's output, the paper). ``text_calibration``: the
    prompts' pooled text moved out to the training captions' radius (models/text_readout.py); None: when the
    SGTT has it (an exported read-out), False: never, True: required."""
    prompts, num_frames, S = _check_request(prompts, num_frames, num_samples)
    calibrate = resolve_text_calibration(sgtt, text_calibration)
    P = len(prompts)
    device = torch.device(device)
    v, f = _check_mesh(vertices, faces)
    stats = {k: (m.to(device), s.to(device)) for k, (m, s) in _as_stats(latent_stats).items()}

    v_norm, center, scale = normalise_rest(v)
    project = None
    if rigidity != 0:  # built, and a bad value refused, before the ODE; it sees the unit-cube frames
        from amm_lightning.arap import ArapProjection  # scipy's sparse solver: only when asked for

        project = ArapProjection(v_norm, f, rigidity)
    shape, _ = mesh_latents(vae, v_norm, f, device)  # v0_latent (1, n, D)
    n, D = shape.v0_latent.shape[1:]
    for name, (m, sd) in stats.items():
        if m.shape[-1:] != (D,) or sd.shape[-1:] != (D,):
            raise ValueError(f"latent_stats[{name!r}] has {m.shape[-1] if m.ndim else 1} mean / "
                             f"{sd.shape[-1] if sd.ndim else 1} std channels, the VAE's latents have {D}")
    if check_finite and not torch.isfinite(shape.v0_latent).all():
        raise NonFiniteError("the VAE's shape encoding is NaN/Inf (non-finite VAE weights?)")
    m_v, s_v = stats["vertex"]
    shape_lat = ((shape.v0_latent.float() - m_v) / s_v).expand(P * S, n, D)
    token_mask = shape.token_mask.expand(P * S, n)
    rest = torch.as_tensor(v_norm, device=device)  # (N, 3)
    token_pos = rest[shape.token_idx[0]].float()[None].expand(P * S, n, 3)
    C = int(vae.num_chunks(num_frames))
    chunk_mask = torch.ones(P * S, C, dtype=torch.bool, device=device)

    states = text_encoder(prompts)
    text = states.tokens.float().to(device).repeat_interleave(S, dim=0)  # (P*S, L, Dt)
    text_mask = states.mask.bool().to(device).repeat_interleave(S, dim=0)
    null = text_encoder.null(1)

    def velocity(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return guided_velocity(sgtt, x, t, text, text_mask, null.tokens.float().to(device), null.mask.to(device),
                               scale=guidance, max_t=guidance_max_t, shape_latent=shape_lat, token_mask=token_mask,
                               chunk_mask=chunk_mask, token_pos=token_pos, calibrate_text=calibrate)

    def on_step(i: int, t: float, x: torch.Tensor) -> None:
        if check_finite and i == 0 and not torch.isfinite(x).all():  # once: a broken network fails in one step
            raise NonFiniteError(f"the SGTT's output is NaN/Inf after the first ODE step "
                                 f"(guidance {guidance}; non-finite SGTT weights?)")
        if callback is not None:
            callback(i, steps, float(t), x)

    noise = sample_noise((P * S, C, n, D), seed=None if generator is not None else seed,
                         generator=generator, device=device)
    z = sample_ode(velocity, noise, steps=steps, method=sampler, callback=on_step)  # (P*S, C, n, D)
    m_t, s_t = stats["traj"]
    z = z.float() * s_t + m_t
    return _decode_all(vae, shape, z, num_frames, rest, center, scale, project=project,
                       anchor_first_frame=anchor_first_frame, check_finite=check_finite,
                       decode_callback=decode_callback)


def _decode_all(vae, shape, z: torch.Tensor, num_frames: int, rest: torch.Tensor, center, scale: float,
                project, anchor_first_frame: bool, check_finite: bool,
                decode_callback: Callable | None) -> torch.Tensor:
    """Latents (K, C, n, D), de-standardised -> (K, T, N, 3) float32 on the CPU in the input's
    coordinates; ``rest`` (N, 3): the rest pose in the unit cube the VAE reads; ``project``: an
    ArapProjection of that rest pose, or None."""
    K, device = z.shape[0], rest.device
    out = torch.empty(K, num_frames, rest.shape[0], 3, dtype=torch.float32)
    for i in range(K):  # one decode at a time bounds memory on large meshes
        with torch.autocast(device_type=device.type, enabled=False):
            traj = vae.decode(shape, z[i:i + 1], num_frames)[0].float()  # (T, N, 3)
        if check_finite and not torch.isfinite(traj).all():
            raise NonFiniteError(f"the VAE decoded NaN/Inf for sample {i} (non-finite VAE weights?)")
        if anchor_first_frame:
            traj = traj - traj[:1]
        pos = rest[None] + traj  # (T, N, 3) in the unit cube
        if project is not None:
            pos = torch.from_numpy(project(pos.cpu().numpy())).to(device)
        out[i] = (pos.double() * scale + torch.as_tensor(center, device=device)).float().cpu()
        if decode_callback is not None:
            decode_callback(i, K)
    return out
