"""What sampling checks before it spends anything (the Animator, amm_lightning/animator.py,
and amm-sample, amm_lightning/sample.py, share these): numeric arguments, the input mesh
(path, trimesh or arrays), output naming, and the memory a request would take.

Before anything is allocated, the cost of a request (frames x vertices x samples through the
decoder, the flow's attention over chunks x tokens, previews' pixels) is estimated and
compared with ``memory_limit_gib`` (default: DEFAULT_MEMORY_LIMIT_GIB); a request over it
is refused with what it would take (SampleError), never left to exhaust the machine.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import numpy as np

GIB = float(1 << 30)
MAX_GUIDANCE = 100.0  # paper: 3; beyond ~100 the guided velocity is noise amplified
MAX_STEPS = 10_000
# default ODE steps of amm-sample and Animator: 16 Euler steps stay within 3.5% of Euler 64's
# motion (seed-to-seed: 130%) with the generation metrics within 2.5% (bench/solver_table.py on
# the demo bundle; the paper samples 64, --steps 64 gives that)
DEFAULT_STEPS = 16
# classifier-free guidance: scale and the largest flow time t it is applied at (t = 1: noise;
# flow/cfg.py). The paper's: 3.0 at every step. A bundle records its own defaults (the training
# config's model.sample_guidance / sample_guidance_max_t: `sampling_defaults`), these are for
# bundles without the record
DEFAULT_GUIDANCE = 3.0
DEFAULT_GUIDANCE_MAX_T = 1.0
# the ARAP projection of each decoded animation (amm_lightning/arap.py): 0 = the decoder's output
# (the paper); a bundle records its own (model.sample_rigidity), this is for bundles without it
DEFAULT_RIGIDITY = 0.0
MAX_RIGIDITY = 1e4
MAX_FPS = 1000.0
MAX_SEED = 2 ** 63 - 1
MIN_PREVIEW_SIZE = 16  # room for the panel labels
MAX_PREVIEW_SIZE = 16384


def _physical_memory_gib() -> float:
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / GIB
    except (ValueError, OSError, AttributeError):
        return 16.0


# half the machine, at most 8 GiB: a careless request stays far from the OOM killer
DEFAULT_MEMORY_LIMIT_GIB = round(min(8.0, 0.5 * _physical_memory_gib()), 1)


class SampleError(ValueError):
    """A bad argument, input or bundle; the message is one line naming the problem."""


class PromptTruncatedWarning(UserWarning):
    """A prompt longer than the text encoder reads (it sees only the first tokens)."""


# ----------------------------------------------------------------------------- value checks

def check_number(name: str, value: Any, lo: float, hi: float, integer: bool = False) -> float:
    """A finite number in [lo, hi] (whole when ``integer``); SampleError naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise SampleError(f"{name} {value!r:.40} is not a number")
    if not math.isfinite(float(value)):
        raise SampleError(f"{name} {value}: must be a finite number")
    if integer and float(value) != int(value):
        raise SampleError(f"{name} {value}: must be a whole number")
    if not lo <= value <= hi:
        shown = (lambda x: f"{int(x)}") if integer else (lambda x: f"{x:.6g}")
        raise SampleError(f"{name} {shown(value)}: must be between {shown(lo)} and {shown(hi)}")
    return int(value) if integer else float(value)


def sampling_defaults(record: Any, where: str = "bundle") -> dict[str, float]:
    """A bundle's recorded sampling defaults ({"guidance", "guidance_max_t", "rigidity"}, any may be
    absent) merged over the global ones; a record that is not numbers in range is refused
    (SampleError naming ``where``): a bundle is untrusted input."""
    out = {"guidance": DEFAULT_GUIDANCE, "guidance_max_t": DEFAULT_GUIDANCE_MAX_T, "rigidity": DEFAULT_RIGIDITY}
    if record is None:
        return out
    if not isinstance(record, dict) or set(record) - set(out):
        raise SampleError(f"{where}: 'sampling' must be an object with some of 'guidance', 'guidance_max_t', "
                          f"'rigidity', got {str(record)[:80]!r}")
    for key, hi in (("guidance", MAX_GUIDANCE), ("guidance_max_t", 1.0), ("rigidity", MAX_RIGIDITY)):
        if key in record:
            out[key] = check_number(f"{where}: sampling.{key}", record[key], 0.0, hi)
    return out


def resolve_guidance(defaults: dict, guidance=None, guidance_max_t=None) -> tuple[float, float]:
    """(guidance, guidance_max_t): the ones given, else ``defaults``' (``sampling_defaults``)."""
    return (defaults["guidance"] if guidance is None else guidance,
            defaults["guidance_max_t"] if guidance_max_t is None else guidance_max_t)


def resolve_rigidity(defaults: dict, rigidity=None) -> float:
    """The ARAP rigidity given, else ``defaults``' (``sampling_defaults``), checked (SampleError)."""
    value = defaults.get("rigidity", DEFAULT_RIGIDITY) if rigidity is None else rigidity
    return check_number("rigidity", value, 0.0, MAX_RIGIDITY)


def check_request(num_frames, num_steps, guidance, num_samples, seed, fps=30.0, names=None,
                  guidance_max_t=DEFAULT_GUIDANCE_MAX_T) -> None:
    """The numeric sampling arguments; ``names`` maps them to CLI flags for the messages."""
    n = {"num_frames": "num_frames", "num_steps": "num_steps", "guidance": "guidance",
         "num_samples": "num_samples", "seed": "seed", "fps": "fps", "guidance_max_t": "guidance_max_t",
         **(names or {})}
    check_number(n["num_frames"], num_frames, 1, 10 ** 12, integer=True)
    check_number(n["num_steps"], num_steps, 1, MAX_STEPS, integer=True)
    check_number(n["guidance"], guidance, 0.0, MAX_GUIDANCE)
    check_number(n["guidance_max_t"], guidance_max_t, 0.0, 1.0)
    check_number(n["num_samples"], num_samples, 1, 10 ** 9, integer=True)
    check_number(n["seed"], seed, 0, MAX_SEED, integer=True)
    check_number(n["fps"], fps, 1e-3, MAX_FPS)


# ----------------------------------------------------------------------------- cost model

def _gib(nbytes: float) -> str:
    g = nbytes / GIB
    return f"{g:,.0f} GiB" if g >= 100 else f"{g:.3g} GiB"


def preview_bytes(num_frames: int, size: int, panels: int = 2) -> float:
    """Rendering T frames of ``panels`` size x size panels: the frame stacks (rendered,
    labelled, side by side, GIF palette) plus one frame's z-buffer and shading arrays."""
    return float(num_frames) * size * size * 3 * panels * 4 + float(size) * size * 64


def animation_bytes(num_vertices: int, raw_vertices: int, num_frames: int, num_outputs: int,
                    dims: dict, rigidity: float = 0.0) -> dict[str, float]:
    """Peak working memory of animating (bytes per part), from the networks' sizes ``dims``
    (vae_width, tokens, latent_dim, chunk_size, sgtt_width, sgtt_heads, text_len, attn_elems). Upper
    bounds plus a margin (measured peaks: see below)."""
    N, R, T, B = float(num_vertices), float(raw_vertices), float(num_frames), float(num_outputs)
    K = math.ceil(T / 16)
    n = float(dims["tokens"])
    seq = K * n + dims["text_len"]  # joint attention: chunks x tokens + text tokens
    flow_batch = 2 * B  # classifier-free guidance: conditional and null in one batch
    parts = {
        "result": B * T * N * 3 * 4,
        # one block's activations (attention, MLP, modulation), the solver's copies of x; the
        # attention scores are not materialised (SDPA's fused kernels, masked too: measured on
        # torch 2.13 CPU, +20 MB where the score matrix would be 2 GB)
        "flow": flow_batch * seq * dims["sgtt_width"] * 4 * 16 + B * K * n * dims["latent_dim"] * 4 * 6,
        "decode": K * N * (dims["vae_width"] * 4 * 8 + dims["chunk_size"] * 3 * 4 * 3),
        # shape encoding: per-vertex features plus one attention score block (the VAE bounds it)
        "encode": N * dims["vae_width"] * 4 * 8 + dims.get("attn_elems", 0) * 4,
        "write": T * (N * 3 * 8 * 2 + R * 3 * 4 * 4),  # float64 frames, raw frames, GLB targets
    }
    if rigidity:  # the ARAP projection of one decoded animation at a time (amm_lightning/arap.py)
        from amm_lightning.arap import arap_bytes

        parts["arap"] = arap_bytes(int(N), int(T))
    # measured peaks were up to 5% above the sum (tiny models, 162-10242 vertices, 64-4096 frames)
    parts["margin"] = 0.25 * sum(parts.values())
    return parts


def describe_cost(parts: dict[str, float]) -> str:
    return ", ".join(f"{k} {_gib(v)}" for k, v in sorted(parts.items(), key=lambda kv: -kv[1]) if v >= 1 << 20)


def check_cost(parts: dict[str, float], limit_gib: float, what: str, flag: str = "memory_limit_gib") -> float:
    total = sum(parts.values())
    if total > limit_gib * GIB:
        need = math.ceil(total / GIB * 10) / 10
        raise SampleError(f"{what} needs about {_gib(total)} ({describe_cost(parts)}), over the "
                          f"{limit_gib:g} GiB limit; ask for less or raise the limit ({flag} {need:.1f})")
    return total


# ----------------------------------------------------------------------------- meshes

def as_static_mesh(mesh: Any):
    """A path, a trimesh.Trimesh / Scene, a StaticMesh or (vertices, faces) -> StaticMesh."""
    import trimesh

    from amm_lightning.io import MeshInputError, StaticMesh, load_static_mesh, static_mesh_from_arrays
    from amm_lightning.io.mesh_input import weld_parts

    if isinstance(mesh, StaticMesh):
        return mesh
    if isinstance(mesh, (str, os.PathLike)):
        return load_static_mesh(mesh)
    if isinstance(mesh, trimesh.Scene):
        parts = [g for g in mesh.dump(concatenate=False) if isinstance(g, trimesh.Trimesh) and len(g.faces)]
        if not parts:
            raise MeshInputError("scene: no triangle faces")
        return weld_parts(parts, "scene")
    if isinstance(mesh, trimesh.Trimesh):
        return weld_parts([mesh], "mesh")
    if isinstance(mesh, (tuple, list)) and len(mesh) == 2:
        return static_mesh_from_arrays(mesh[0], mesh[1], "arrays")
    raise SampleError(f"mesh must be a file path, a trimesh.Trimesh or (vertices, faces), "
                      f"got {type(mesh).__name__}")


def output_paths(out: str | os.PathLike, num_prompts: int, num_samples: int) -> list[Path]:
    """One path per (prompt, sample), prompt-major: OUT as given for a single result,
    else OUT_p{i}_s{j}.EXT."""
    out = Path(out)
    if num_prompts * num_samples == 1:
        return [out]
    return [out.with_name(f"{out.stem}_p{i}_s{j}{out.suffix}")
            for i in range(num_prompts) for j in range(num_samples)]


def resolve_device(name: str, flag: str = "--device"):
    """cpu, cuda[:i] (when present) or mps (when present); anything else is refused."""
    import torch

    try:
        device = torch.device(name)
    except (RuntimeError, TypeError, ValueError):
        raise SampleError(f"{flag} {name!r} is not a torch device (cpu, cuda, cuda:0, ...)") from None
    if device.type == "meta":
        raise SampleError(f"{flag} meta: meta tensors hold no data; use cpu or cuda")
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise SampleError(f"{flag} {name}: CUDA is not available on this machine")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise SampleError(f"{flag} {name}: only {torch.cuda.device_count()} CUDA device(s)")
    elif device.type == "mps":
        if not (getattr(torch.backends, "mps", None) and torch.backends.mps.is_available()):
            raise SampleError(f"{flag} {name}: Apple MPS is not available on this machine")
    elif device.type != "cpu":
        raise SampleError(f"{flag} {name}: sampling runs on cpu, cuda or mps, not {device.type}")
    return device
