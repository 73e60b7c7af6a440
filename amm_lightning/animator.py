"""Sampling from Python: ``Animator`` (an SGTT bundle, loaded once) turns a static mesh and
text prompt(s) into an ``Animation`` that saves GLB / npz / OBJ frames / previews.

    from amm_lightning import Animator

    animator = Animator.from_bundle("exports/sgtt_tiny", device="cpu")
    result = animator("dragon.glb", "a dragon flaps its wings", num_frames=32, num_steps=16, seed=0)
    result.save_glb("out/dragon.glb")   # result.vertices: (prompts x samples, T, N, 3) float32

Loading is amm_lightning.bundles.load_sampling_bundle (the VAE folder's hash and the text
encoder's weights hash are checked); the animation is animate() (amm_lightning/animate.py).
``amm-sample`` (amm_lightning/sample.py) is this object plus argument and path checks.
Refusals are SampleError / BundleError / MeshInputError, each one line.
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch

from amm_lightning.sampling import (DEFAULT_MEMORY_LIMIT_GIB, DEFAULT_STEPS, MAX_PREVIEW_SIZE, MIN_PREVIEW_SIZE,
                                    PromptTruncatedWarning, SampleError, animation_bytes, as_static_mesh,
                                    check_cost, check_number, check_request, output_paths, preview_bytes,
                                    resolve_device, resolve_guidance, resolve_rigidity, sampling_defaults)


def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split())


class Animation:
    """What an Animator call returns: ``vertices`` float32 (P*S, T, N, 3) in the input's own
    coordinates, prompt-major (all samples of prompt 0 first); ``mesh`` the welded input
    (StaticMesh: faces, parts, materials); ``prompts``, ``num_samples``, ``seed``."""

    def __init__(self, vertices: np.ndarray, mesh, prompts: list[str], num_samples: int, seed: int,
                 memory_limit_gib: float = DEFAULT_MEMORY_LIMIT_GIB):
        self.vertices, self.mesh, self.prompts = vertices, mesh, prompts
        self.num_samples, self.seed, self.memory_limit_gib = num_samples, seed, memory_limit_gib

    @property
    def faces(self) -> np.ndarray:
        return self.mesh.faces

    def __len__(self) -> int:
        return len(self.vertices)

    def frames(self, k: int) -> np.ndarray:
        """Sample k as float64 (T, N, 3), the precision the writers take."""
        return self.vertices[k].astype(np.float64)

    def prompt(self, k: int) -> str:
        return self.prompts[k // self.num_samples]

    def paths(self, out, derived=()) -> list[Path]:
        """OUT for one result, else OUT_p{i}_s{j}.EXT (prompt i, sample j). Refused
        (SampleError) when one of them, or a file ``derived(path)`` names, is the input mesh
        or one of its glTF resources."""
        paths = output_paths(out, len(self.prompts), self.num_samples)
        self._refuse_inputs([q for p in paths for q in [p, *(f(p) for f in derived)]])
        return paths

    def _refuse_inputs(self, targets: list[Path]) -> None:
        from amm_lightning.io.mesh_input import gltf_resources
        from amm_lightning.io.output_paths import OutputPathError, check_outputs

        src = Path(self.mesh.source) if self.mesh.source and Path(self.mesh.source).is_file() else None
        inputs = [("mesh", src)] + [("mesh", r) for r in gltf_resources(src)] if src else []
        try:
            check_outputs([("save", q, "dir" if q.is_dir() else "file") for q in targets], inputs)
        except OutputPathError as e:
            raise SampleError(str(e)) from None

    def save_glb(self, path, fps: float = 30.0, interpolation: str = "linear") -> list[Path]:
        """Animated GLB(s) with the input's parts, materials and UVs; morph weights at ``fps``."""
        from amm_lightning.io import write_animated_scene_glb

        check_number("fps", fps, 1e-3, 1000.0)
        return [write_animated_scene_glb(p, self.mesh, self.frames(k), fps=fps,
                                         interpolation=interpolation.upper(), name=self.prompt(k)[:64])
                for k, p in enumerate(self.paths(path))]

    def save_npz(self, path, fps: float = 30.0) -> list[Path]:
        """vertices (T, N, 3) float32, faces, fps, prompt (np.load without pickle)."""
        from amm_lightning.io import write_npz

        return [write_npz(p, self.frames(k), self.faces, fps=fps, prompt=np.array(self.prompt(k)))
                for k, p in enumerate(self.paths(path))]

    def save_obj(self, path) -> list[Path]:
        """One OBJ per frame: OUT_0000.obj ... (or FOLDER/frame_0000.obj)."""
        from amm_lightning.io import write_obj_frames
        from amm_lightning.io.sequence import obj_frame_paths

        out: list[Path] = []
        paths = output_paths(path, len(self.prompts), self.num_samples)
        self._refuse_inputs([q for p in paths for q in obj_frame_paths(p, self.vertices.shape[1])])
        for k, p in enumerate(paths):
            out += write_obj_frames(p, self.frames(k), self.faces)
        return out

    def save_preview(self, path, size: int = 256, fps: float = 30.0) -> list[Path]:
        """GIF (or MP4) of input | generation side by side + a PNG contact sheet, per result."""
        from amm_lightning.render import render_comparison, write_preview

        size = check_number("preview size", size, MIN_PREVIEW_SIZE, MAX_PREVIEW_SIZE, integer=True)
        check_cost({"preview": preview_bytes(self.vertices.shape[1], size)}, self.memory_limit_gib,
                   f"a {size} px preview of {self.vertices.shape[1]} frames")
        from amm_lightning.render.preview import contact_sheet_path

        out: list[Path] = []
        for k, p in enumerate(self.paths(path, derived=(contact_sheet_path,))):
            frames = self.frames(k)
            rest = np.broadcast_to(self.mesh.vertices, frames.shape)
            video = render_comparison([("input", rest), (self.prompt(k)[:40], frames)], self.faces, size=size)
            out += write_preview(p, video, fps=min(fps, 30.0))
        return out

    def metrics(self) -> list[dict]:
        """Generation metrics (AMD, rho_abn2, LRE, SIR) of each result against the input."""
        from amm_lightning.modules.generation_metrics import generation_metrics

        return [generation_metrics(self.frames(k), self.faces, rest=self.mesh.vertices) for k in range(len(self))]


class Animator:
    """An SGTT + its frozen VAE + text encoder, ready to animate meshes. Build it with
    ``Animator.from_bundle(path, device=...)``; call it with a mesh and prompt(s)."""

    def __init__(self, sgtt, vae, text_encoder, latent_stats: dict, device="cpu",
                 memory_limit_gib: float = DEFAULT_MEMORY_LIMIT_GIB, name: str = "bundle",
                 sampling: dict | None = None):
        self.sgtt, self.vae, self.text_encoder, self.latent_stats = sgtt, vae, text_encoder, latent_stats
        # default guidance ({"guidance", "guidance_max_t"}): the bundle's record, else the paper's
        self.sampling = sampling_defaults(sampling, name)
        self.device, self.name = torch.device(device), name
        self.memory_limit_gib = float(memory_limit_gib)

    @classmethod
    def from_bundle(cls, path, device="cpu", vae_bundle: str | None = None,
                    memory_limit_gib: float = DEFAULT_MEMORY_LIMIT_GIB) -> "Animator":
        """Load an SGTT bundle (amm-export's output, holding or naming its VAE bundle)."""
        from amm_lightning.bundles import load_sampling_bundle

        dev = resolve_device(str(device), flag="device")
        b = load_sampling_bundle(path, vae_bundle, device=dev)
        return cls(b["sgtt"], b["vae"].net, b["text_encoder"], b["latent_stats"], dev,
                   memory_limit_gib, str(path), b["sampling"])

    # ------------------------------------------------------------------ checks
    def dims(self, num_vertices: int) -> dict:
        vae, sgtt = self.vae, self.sgtt
        fps_count = getattr(vae, "fps_count", None)
        tokens = fps_count or min(num_vertices, max(getattr(vae, "min_tokens", 512),
                                                    round(getattr(vae, "fps_ratio", 0.125) * num_vertices)))
        return {"vae_width": getattr(vae, "width", 512), "tokens": tokens,
                "chunk_size": getattr(vae, "L_C", 24), "sgtt_width": getattr(sgtt, "width", 512),
                "sgtt_heads": getattr(sgtt, "heads", 8), "latent_dim": getattr(sgtt, "latent_dim", 32),
                "text_len": getattr(self.text_encoder, "max_length", 77),
                "attn_elems": min(getattr(getattr(vae, "cfg", None), "attn_max_elems", 1 << 26),
                                  float(num_vertices) ** 2)}

    def estimate(self, mesh, num_frames: int, num_outputs: int, rigidity: float = 0.0) -> dict[str, float]:
        """Bytes per part that animating ``mesh`` would take (see sampling.animation_bytes)."""
        raw = int(mesh.info.get("raw_vertices", len(mesh.vertices)))
        return animation_bytes(len(mesh.vertices), raw, num_frames, num_outputs, self.dims(len(mesh.vertices)),
                               rigidity)

    def truncated_prompts(self, prompts: Sequence[str]) -> list[tuple[int, int]]:
        """(index, token count) of each prompt longer than the text encoder reads."""
        tok, limit = getattr(self.text_encoder, "tokenizer", None), getattr(self.text_encoder, "max_length", None)
        if tok is None or limit is None:
            return []
        out = []
        for i, p in enumerate(prompts):
            n = len(tok(p, truncation=False, verbose=False)["input_ids"])
            if n > limit:
                out.append((i, n))
        return out

    # ------------------------------------------------------------------ sampling
    def __call__(self, mesh, prompts: str | Sequence[str], num_frames: int = 64, num_steps: int = DEFAULT_STEPS,
                 guidance: float | None = None, seed: int = 0, generator: torch.Generator | None = None,
                 guidance_max_t: float | None = None,
                 num_samples: int = 1, sampler: str = "euler", callback: Callable | None = None,
                 progress: bool = False, decode_callback: Callable | None = None,
                 rigidity: float | None = None, text_calibration: bool | None = None) -> Animation:
        """Animate ``mesh`` (a file path, trimesh.Trimesh, or (vertices, faces)) with each
        prompt ``num_samples`` times. ``callback(step, num_steps, t, latents)`` after each ODE
        step; ``progress=True`` shows a progress bar. Deterministic for a seed / generator.
        ``guidance`` (CFG scale) and ``guidance_max_t`` (guidance only for t <= it; t = 1: noise;
        1.0 = every step, the paper): None takes the bundle's defaults (``self.sampling``).
        ``rigidity``: the ARAP projection of each decoded animation (amm_lightning/arap.py; 0: the
        decoder's output, the paper); None: the bundle's (``self.sampling["rigidity"]``).
        ``text_calibration``: the prompts' pooled text moved out to the training captions' radius
        (models/text_readout.py); None: when the bundle has it, False: never."""
        from amm_lightning.animate import NonFiniteError, animate

        prompts = [prompts] if isinstance(prompts, str) else list(prompts)
        if not prompts or any(not isinstance(p, str) or not p.strip() for p in prompts):
            raise SampleError("every prompt must be a non-empty string")
        prompts = [p.strip() for p in prompts]
        guidance, guidance_max_t = resolve_guidance(self.sampling, guidance, guidance_max_t)
        rigidity = resolve_rigidity(self.sampling, rigidity)
        check_request(num_frames, num_steps, guidance, num_samples, seed, guidance_max_t=guidance_max_t)
        mesh = as_static_mesh(mesh)
        check_cost(self.estimate(mesh, int(num_frames), len(prompts) * int(num_samples), rigidity),
                   self.memory_limit_gib,
                   f"animating {len(mesh.vertices)} vertices x {int(num_frames)} frames x "
                   f"{len(prompts) * int(num_samples)} result(s)")
        for i, n in self.truncated_prompts(prompts):
            warnings.warn(f"prompt {i + 1} is {len(prompts[i])} characters ({n} tokens); the text encoder "
                          f"reads the first {self.text_encoder.max_length} tokens, the rest is ignored",
                          PromptTruncatedWarning, stacklevel=2)
        bar = _StepBar(int(num_steps), callback) if progress else None
        dbar = _StepBar(len(prompts) * int(num_samples), None, "decoding prompts x samples") if progress else None
        on_decode = decode_callback if dbar is None else dbar.decoded(decode_callback)
        try:
            out = animate(self.vae, self.sgtt, self.text_encoder, mesh.vertices, mesh.faces, prompts,
                          int(num_frames), latent_stats=self.latent_stats, steps=int(num_steps),
                          guidance=float(guidance), guidance_max_t=float(guidance_max_t), sampler=sampler,
                          seed=int(seed), generator=generator,
                          num_samples=int(num_samples), device=self.device, rigidity=rigidity,
                          callback=bar if bar is not None else callback, decode_callback=on_decode,
                          check_finite=True, text_calibration=text_calibration)
        except NonFiniteError as e:
            raise SampleError(f"{self.name}: {_one_line(e)}") from None
        except ValueError as e:  # animate's own checks (e.g. a holistic VAE's frame limit)
            raise SampleError(f"cannot animate {mesh.source or 'the mesh'}: {_one_line(e)}") from None
        finally:
            for b in (bar, dbar):
                if b is not None:
                    b.close()
        return Animation(out.numpy(), mesh, prompts, int(num_samples), int(seed), self.memory_limit_gib)


class _StepBar:
    """A tqdm bar (opened on its first update) that also forwards to the user's callback."""

    def __init__(self, total: int, callback: Callable | None = None, desc: str = "ODE steps"):
        self.total, self.desc, self.callback, self.bar = total, desc, callback, None

    def _update(self) -> None:
        if self.bar is None:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=self.total, desc=self.desc, leave=False)
        self.bar.update(1)

    def __call__(self, step: int, steps: int, t: float, x) -> None:
        self._update()
        if self.callback is not None:
            self.callback(step, steps, t, x)

    def decoded(self, callback: Callable | None):
        def on_decode(i: int, total: int) -> None:
            self._update()
            if callback is not None:
                callback(i, total)
        return on_decode

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
