"""Sampling entry point: any static mesh + text prompt(s) -> animated GLB / npz / OBJ frames,
a preview and generation metrics (paper Sec. "Diffusion Pipeline", inference).

    python -m amm_lightning.sample --bundle exports/sgtt_tiny --mesh dragon.glb \\
        --prompt "a dragon flaps its wings" --frames 64 --out out/dragon.glb --preview out/dragon.gif

Pipeline: load_static_mesh (all parts merged in world space, welded as data_prep does) ->
animate() (amm_lightning/animate.py: normalise, encode, flow ODE with CFG, decode, map back to
the input's own coordinates) -> writers (amm_lightning/io) -> preview (amm_lightning/render)
-> generation metrics (modules/generation_metrics.py) as a table and JSON.

Bundle: what `amm-export` writes for an SGTT checkpoint (modules/sgtt_module.py,
complete_sgtt_bundle): config.json names the SGTT and records "vae_bundle" {path, hash} (the
VAE bundle copied into BUNDLE/vae) and "text_encoder" {name, weights_hash}. The VAE folder's
hash and the text encoder's weights hash must match, otherwise the pair is refused;
--vae-bundle points at another copy of the same VAE (its hash is checked too).

Frames: the generator works in chunks of 16 frames. --frames T (a whole number >= 1) samples
ceil(T / 16) chunks and keeps the first T decoded frames (e.g. 40 -> 3 chunks = 48 frames,
trimmed to 40); chunk counts training never saw (48 = 3 chunks) work.

Output naming: one prompt and one sample write --out as given; otherwise OUT_p{i}_s{j}.EXT
for prompt i, sample j (the same for previews and metrics files).

Bad inputs (a mesh without faces, NaN vertices, a file that is not a mesh, a blank prompt,
--frames 0 or not a whole number, a VAE/SGTT pair that does not belong together, a bundle
of another format version, ...) print one line `amm-sample: error: ...` and exit 2; --debug
shows the traceback instead.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

PROG = "amm-sample"
FORMATS = ("glb", "npz", "obj")
CHUNK_FRAMES = 16


class SampleError(ValueError):
    """A bad argument, input or bundle; the message is one line naming the problem."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, exit 2 (argparse's default adds the usage)
        print(f"{PROG}: error: {message}", file=sys.stderr)
        raise SystemExit(2)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog=PROG, description="static mesh + text prompt -> animated mesh (SGTT + DyMeshVAE-Flex)")
    p.add_argument("--bundle", required=True, help="SGTT bundle folder (holds or names its VAE bundle)")
    p.add_argument("--mesh", required=True, help="input mesh: .glb .gltf .obj .ply .off .stl")
    p.add_argument("--prompt", action="append", required=True,
                   help="text prompt; repeat for several prompts in one batched run")
    p.add_argument("--frames", default="64", help="number of frames T (whole number >= 1; "
                   "ceil(T/16) chunks are sampled and the first T frames kept)")
    p.add_argument("--out", required=True, help="output file (.glb / .npz / .obj) or folder (obj)")
    p.add_argument("--format", choices=FORMATS, default=None,
                   help="output format (default: from --out's suffix)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--guidance", type=float, default=3.0, help="classifier-free guidance scale")
    p.add_argument("--steps", type=int, default=64, help="ODE steps (paper: 64)")
    p.add_argument("--sampler", choices=("euler", "midpoint", "heun"), default="euler")
    p.add_argument("--num-samples", type=int, default=1, help="samples per prompt")
    p.add_argument("--device", default="cpu", help="cpu, cuda, cuda:1, ...")
    p.add_argument("--fps", type=float, default=30.0, help="playback rate of the GLB (data: 30)")
    p.add_argument("--interpolation", choices=("linear", "step"), default="linear",
                   help="GLB morph-weight interpolation between frames")
    p.add_argument("--vae-bundle", default=None, help="override the VAE bundle the SGTT bundle names")
    p.add_argument("--preview", default=None, help="also render out.gif (or out.mp4 with "
                   "imageio-ffmpeg installed) + a PNG contact sheet, input next to generation")
    p.add_argument("--preview-size", type=int, default=256)
    p.add_argument("--no-metrics", action="store_true", help="skip the generation metrics")
    p.add_argument("--debug", action="store_true", help="show tracebacks instead of one-line errors")
    return p


# ----------------------------------------------------------------------------- argument checks

def parse_frames(text: str) -> int:
    """--frames: a whole number >= 1 ("64", "48"; "1.5", "0", "-3", "x" are refused)."""
    try:
        value = float(text)
    except (TypeError, ValueError):
        raise SampleError(f"--frames {text!r} is not a number") from None
    if not np.isfinite(value) or value != int(value):
        raise SampleError(f"--frames {text!r} is not a whole number of frames")
    if value < 1:
        raise SampleError(f"--frames {text!r}: need at least 1 frame")
    return int(value)


def chunk_plan(num_frames: int) -> tuple[int, int]:
    """(chunks, sampled frames) for T frames: ceil(T / 16) chunks, T kept of chunks * 16."""
    chunks = -(-num_frames // CHUNK_FRAMES)
    return chunks, chunks * CHUNK_FRAMES


def check_prompts(prompts: list[str]) -> list[str]:
    for i, p in enumerate(prompts):
        if not p.strip():
            raise SampleError(f"--prompt {i + 1} is empty or only spaces")
    return [p.strip() for p in prompts]


def output_format(out: str, fmt: str | None) -> str:
    suffix = Path(out).suffix.lower().lstrip(".")
    if fmt is None:
        if suffix in FORMATS:
            return suffix
        if suffix == "gltf":
            raise SampleError(f"--out {out}: write .glb (binary glTF); .gltf is not written")
        raise SampleError(f"--out {out}: cannot tell the format from the suffix; "
                          f"use .glb, .npz, .obj or --format")
    if fmt == "obj" and suffix in ("", "obj"):
        return fmt
    if suffix != fmt:
        raise SampleError(f"--out {out} does not end in .{fmt} (--format {fmt})")
    return fmt


def output_paths(out: str, fmt: str, num_prompts: int, num_samples: int) -> list[Path]:
    """One path per (prompt, sample), prompt-major like animate()'s output."""
    out = Path(out)
    if num_prompts * num_samples == 1:
        return [out]
    suffix = out.suffix if out.suffix else ""
    return [out.with_name(f"{out.stem}_p{i}_s{j}{suffix}")
            for i in range(num_prompts) for j in range(num_samples)]


def resolve_device(name: str):
    import torch

    try:
        device = torch.device(name)
    except (RuntimeError, TypeError):
        raise SampleError(f"--device {name!r} is not a torch device (cpu, cuda, cuda:0, ...)") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise SampleError(f"--device {name}: CUDA is not available on this machine")
    if device.type == "cuda" and device.index is not None and device.index >= torch.cuda.device_count():
        raise SampleError(f"--device {name}: only {torch.cuda.device_count()} CUDA device(s)")
    return device


# ----------------------------------------------------------------------------- bundles

def load_sampling_bundle(bundle_dir: str | Path, vae_bundle: str | None = None, device="cpu",
                         text_encoder: bool = True) -> dict[str, Any]:
    """SGTT bundle -> {"sgtt", "vae" (FrozenVAE), "text_encoder", "config", "vae_dir"}.

    Loading is modules/sgtt_module.load_sgtt_bundle (the VAE folder's hash must be the one
    recorded at export; the text encoder's weights hash too). ``vae_bundle`` replaces the
    recorded VAE folder (its hash is still checked). Refusals: SampleError / BundleError.
    """
    from amm_lightning.bundle import BundleError, load_bundle, read_bundle_config
    from amm_lightning.data.latent_shards import bundle_hash
    from amm_lightning.encode_latents import load_frozen_vae
    from amm_lightning.modules.sgtt_module import SGTTBundle, load_sgtt_bundle

    bundle = Path(bundle_dir)
    if not bundle.is_dir():
        raise SampleError(f"{bundle}: bundle folder not found")
    config, net_class, _ = read_bundle_config(bundle)  # format version + network checked first
    if net_class != "SGTT":
        raise SampleError(f"{bundle}: is a {net_class} bundle; sampling needs an SGTT bundle "
                          f"(which holds or names its VAE)")
    try:
        if vae_bundle is None:
            loaded = load_sgtt_bundle(bundle, device)
            ref = config.get("vae_bundle") or {}
            vae_dir = Path(ref["path"]) if Path(ref["path"]).is_absolute() else bundle / ref["path"]
        else:
            vae_dir = Path(vae_bundle)
            ref = config.get("vae_bundle")
            if not (isinstance(ref, dict) and isinstance(ref.get("hash"), str)):
                raise SampleError(f"{bundle}/config.json: no 'vae_bundle' {{path, hash}} entry")
            try:
                vae_hash = bundle_hash(vae_dir)
            except FileNotFoundError as e:
                raise SampleError(f"--vae-bundle {vae_dir}: {e}") from None
            if vae_hash != ref["hash"]:
                raise SampleError(f"VAE/SGTT pair does not belong together: {bundle} was trained on "
                                  f"VAE {ref['hash'][:12]}..., --vae-bundle {vae_dir} is {vae_hash[:12]}...")
            sgtt = load_bundle(bundle).net.to(device).eval()
            loaded = SGTTBundle(bundle, sgtt, load_frozen_vae(vae_dir, device),
                                config.get("text_encoder"), config)
    except BundleError:
        raise
    except (FileNotFoundError, ValueError) as e:  # load_frozen_vae: missing files / bad stats
        raise SampleError(" ".join(str(e).split())) from None
    sgtt, vae = loaded.sgtt.requires_grad_(False), loaded.vae
    latent_dim = getattr(vae.net, "latent_dim", None)
    if latent_dim is not None and getattr(sgtt, "latent_dim", latent_dim) != latent_dim:
        raise SampleError(f"VAE/SGTT pair does not belong together: SGTT latent_dim "
                          f"{sgtt.latent_dim} != VAE latent_dim {latent_dim}")
    encoder = None
    if text_encoder:
        try:
            encoder = loaded.text_encoder(device)
        except BundleError:
            raise
        except (ValueError, TypeError, OSError) as e:
            raise SampleError(f"{bundle}: cannot build its text encoder: {' '.join(str(e).split())}") from None
        if int(encoder.dim) != int(getattr(sgtt, "text_dim", encoder.dim)):
            raise SampleError(f"{bundle}: SGTT text_dim {sgtt.text_dim} != text encoder "
                              f"{encoder.name!r} dim {encoder.dim}")
    return {"sgtt": sgtt, "vae": vae, "text_encoder": encoder, "config": config, "vae_dir": vae_dir,
            "latent_stats": loaded.latent_stats}  # the SGTT's own (or for old bundles the VAE's)


# ----------------------------------------------------------------------------- timing

class StageTimer:
    """Seconds per sampling stage, measured by wrapping the methods animate() calls (so the
    timed code is exactly the sampling path): text encoder, VAE encode_shape, SGTT forward
    (every ODE step, CFG included), VAE decode."""

    def __init__(self):
        self.seconds: dict[str, float] = {}
        self.calls: dict[str, int] = {}

    def _timed(self, fn, stage: str):
        def timed(*args, **kwargs):
            t = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.seconds[stage] = self.seconds.get(stage, 0.0) + time.perf_counter() - t
                self.calls[stage] = self.calls.get(stage, 0) + 1
        return timed

    def wrap(self, obj, method: str, stage: str) -> None:
        setattr(obj, method, self._timed(getattr(obj, method), stage))

    def wrap_encoder(self, encoder, stage: str = "text"):
        timer = self

        class _Timed:
            __call__ = staticmethod(timer._timed(encoder, stage))

            def __getattr__(self, name):
                return getattr(encoder, name)
        return _Timed()


# ----------------------------------------------------------------------------- writing

def write_output(path: Path, fmt: str, mesh, frames: np.ndarray, fps: float, interpolation: str,
                 prompt: str) -> list[Path]:
    from amm_lightning.io import write_animated_scene_glb, write_npz, write_obj_frames

    if fmt == "glb":
        return [write_animated_scene_glb(path, mesh, frames, fps=fps,
                                         interpolation=interpolation.upper(), name=prompt[:64])]
    if fmt == "npz":
        return [write_npz(path, frames, mesh.faces, fps=fps, prompt=np.array(prompt))]
    return write_obj_frames(path, frames, mesh.faces)


def _print(msg: str) -> None:
    print(msg, flush=True)


def run(args: argparse.Namespace) -> dict[str, Any]:
    """The command behind main(); returns a summary (paths, timings, metrics)."""
    from amm_lightning.io import load_static_mesh
    from amm_lightning.render import PREVIEW_SUFFIXES

    t_start = time.perf_counter()
    timings: dict[str, float] = {}
    prompts = check_prompts(args.prompt)
    num_frames = parse_frames(args.frames)
    if args.num_samples < 1:
        raise SampleError(f"--num-samples {args.num_samples}: need at least 1")
    if args.steps < 1:
        raise SampleError(f"--steps {args.steps}: need at least 1")
    if not args.fps > 0:
        raise SampleError(f"--fps {args.fps}: must be > 0")
    fmt = output_format(args.out, args.format)
    if args.preview and Path(args.preview).suffix.lower() not in PREVIEW_SUFFIXES:
        raise SampleError(f"--preview {args.preview}: must end in .gif or .mp4")
    device = resolve_device(args.device)
    chunks, sampled = chunk_plan(num_frames)
    if sampled != num_frames:
        _print(f"frames: {num_frames} is not a multiple of {CHUNK_FRAMES}: sampling {chunks} chunks "
               f"({sampled} frames) and keeping the first {num_frames}")

    mesh = load_static_mesh(args.mesh)
    _print(f"mesh: {args.mesh}: {len(mesh.vertices)} vertices / {len(mesh.faces)} faces after welding "
           f"({mesh.info['raw_vertices']} in the file, {mesh.info['parts']} part(s))")
    timings["load_mesh"] = time.perf_counter() - t_start

    t = time.perf_counter()
    loaded = load_sampling_bundle(args.bundle, args.vae_bundle, device=device)
    timings["load_bundle"] = time.perf_counter() - t
    _print(f"bundle: {args.bundle} (VAE {loaded['vae_dir']}, text encoder {loaded['text_encoder'].name})")

    from amm_lightning.animate import animate

    stages = StageTimer()
    stages.wrap(loaded["vae"].net, "encode_shape", "encode")
    stages.wrap(loaded["vae"].net, "decode", "decode")
    stages.wrap(loaded["sgtt"], "forward", "flow")
    encoder = stages.wrap_encoder(loaded["text_encoder"])
    t = time.perf_counter()
    try:
        out = animate(loaded["vae"].net, loaded["sgtt"], encoder, mesh.vertices, mesh.faces,
                      prompts, num_frames, latent_stats=loaded["latent_stats"], steps=args.steps,
                      guidance=args.guidance, sampler=args.sampler, seed=args.seed,
                      num_samples=args.num_samples, device=device)
    except ValueError as e:  # animate's own argument checks (e.g. a holistic VAE's frame limit)
        raise SampleError(f"cannot animate {args.mesh}: {' '.join(str(e).split())}") from None
    frames_all = out.numpy().astype(np.float64)  # (P*S, T, N, 3)
    timings["animate"] = time.perf_counter() - t
    timings.update({f"animate.{k}": v for k, v in stages.seconds.items()})
    _print(f"animated: {len(prompts)} prompt(s) x {args.num_samples} sample(s), {num_frames} frames, "
           f"{args.steps} {args.sampler} steps in {timings['animate']:.1f} s")

    paths = output_paths(args.out, fmt, len(prompts), args.num_samples)
    previews = (output_paths(args.preview, "", len(prompts), args.num_samples)
                if args.preview else [None] * len(paths))
    results = []
    t_write = t_preview = t_metrics = 0.0
    for k, (path, preview) in enumerate(zip(paths, previews)):
        prompt = prompts[k // args.num_samples]
        frames = frames_all[k]
        entry: dict[str, Any] = {"prompt": prompt, "sample": k % args.num_samples,
                                 "seed": args.seed, "frames": num_frames}
        t = time.perf_counter()
        entry["outputs"] = [str(p) for p in write_output(path, fmt, mesh, frames, args.fps,
                                                         args.interpolation, prompt)]
        t_write += time.perf_counter() - t
        if preview is not None:
            from amm_lightning.render import render_comparison, write_preview

            t = time.perf_counter()
            rest = np.broadcast_to(mesh.vertices, frames.shape)
            video = render_comparison([("input", rest), (prompt[:40], frames)], mesh.faces,
                                      size=args.preview_size)
            entry["preview"] = [str(p) for p in write_preview(preview, video, fps=min(args.fps, 30.0))]
            t_preview += time.perf_counter() - t
        if not args.no_metrics:
            from amm_lightning.modules.generation_metrics import generation_metrics

            t = time.perf_counter()
            entry["metrics"] = generation_metrics(frames, mesh.faces, rest=mesh.vertices)
            t_metrics += time.perf_counter() - t
        results.append(entry)
    timings.update(write=t_write, preview=t_preview, metrics=t_metrics,
                   total=time.perf_counter() - t_start)
    summary = {"mesh": str(args.mesh), "bundle": str(args.bundle), "format": fmt,
               "steps": args.steps, "guidance": args.guidance, "sampler": args.sampler,
               "fps": args.fps, "results": results, "timings_s": timings}
    if not args.no_metrics:
        from amm_lightning.modules.generation_metrics import (PAPER_REFERENCE, format_table,
                                                              mean_metrics)

        summary["metrics_mean"] = mean_metrics([r["metrics"] for r in results])
        summary["paper_reference"] = PAPER_REFERENCE
        _print(format_table(summary["metrics_mean"]))
        metrics_path = Path(args.out)
        metrics_path = metrics_path.with_name(metrics_path.stem + "_metrics.json")
        metrics_path.parent.mkdir(parents=True, exist_ok=True)
        metrics_path.write_text(json.dumps(summary, indent=2))
        summary["metrics_file"] = str(metrics_path)
    for r in results:
        _print(f"wrote {', '.join(r['outputs'][:2])}{' ...' if len(r['outputs']) > 2 else ''}"
               + (f"; preview {', '.join(r['preview'])}" if "preview" in r else ""))
    if "metrics_file" in summary:
        _print(f"metrics: {summary['metrics_file']}")
    _print("time: " + ", ".join(f"{k} {v:.2f} s" for k, v in timings.items()))
    return summary


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from amm_lightning.bundle import BundleError
    from amm_lightning.io import MeshInputError
    from amm_lightning.render import PreviewError

    try:
        run(args)
    except (SampleError, BundleError, MeshInputError, PreviewError) as e:
        if args.debug:
            raise
        print(f"{PROG}: error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
