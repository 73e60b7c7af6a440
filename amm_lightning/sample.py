"""Sampling entry point: any static mesh + text prompt(s) -> animated GLB / npz / OBJ frames,
a preview and generation metrics (paper Sec. "Diffusion Pipeline", inference).

    python -m amm_lightning.sample --bundle exports/sgtt_tiny --mesh dragon.glb \\
        --prompt "a dragon flaps its wings" --frames 64 --out out/dragon.glb --preview out/dragon.gif

Pipeline: check every argument and output path (nothing loaded yet) -> load_static_mesh (all
parts merged in world space, welded as data_prep does) -> amm_lightning.Animator (animator.py:
the bundle, animate() with a progress bar over the ODE steps, off with --quiet) -> writers
(amm_lightning/io) -> preview (amm_lightning/render) -> generation metrics
(modules/generation_metrics.py) as a table and JSON.

Bundle: what `amm-export` writes for an SGTT checkpoint (amm_lightning/bundles/sgtt.py,
complete_sgtt_bundle): config.json names the SGTT and records "vae_bundle" {path, hash} (the
VAE bundle copied into BUNDLE/vae) and "text_encoder" {name, weights_hash}. The VAE folder's
hash and the text encoder's weights hash must match, otherwise the pair is refused;
--vae-bundle points at another copy of the same VAE (its hash is checked too).

Frames: the generator works in chunks of 16 frames. --frames T (a whole number >= 1) samples
ceil(T / 16) chunks and keeps the first T decoded frames (e.g. 40 -> 3 chunks = 48 frames,
trimmed to 40); chunk counts training never saw (48 = 3 chunks) work.

Output naming: one prompt and one sample write --out as given; otherwise OUT_p{i}_s{j}.EXT
for prompt i, sample j (the same for previews and metrics files).

Outputs never replace an input: an --out / --preview (or a frame, sheet or metrics file
derived from them) that resolves to the mesh (symlinks and hard links too) or lies inside the
bundle is refused, as are outputs under a file, in a folder that cannot be written, or two
results on one file. The memory a request takes (frames x vertices x samples through the
decoder, the flow's attention, preview pixels) is estimated first and refused above
--memory-limit GiB, with the figure it would take.

Bad inputs (a mesh without faces, NaN vertices, a file that is not a mesh, a blank prompt,
--frames 0 or not a whole number, a non-finite --guidance / --fps, a VAE/SGTT pair that does
not belong together, a bundle of another format version, networks that output NaN, ...)
print one line `amm-sample: error: ...` and exit 2, leaving no partial output; --debug shows
the traceback instead.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from amm_lightning.sampling import (DEFAULT_GUIDANCE, DEFAULT_MEMORY_LIMIT_GIB, DEFAULT_STEPS, MAX_FPS,
                                    MAX_GUIDANCE, MAX_PREVIEW_SIZE, MAX_RIGIDITY, MAX_SEED, MAX_STEPS, MIN_PREVIEW_SIZE,
                                    PromptTruncatedWarning, SampleError, check_cost, check_number, preview_bytes,
                                    resolve_device, resolve_guidance, resolve_rigidity)

PROG = "amm-sample"
FORMATS = ("glb", "npz", "obj")
# = models.chunking.CHUNK_STRIDE (the one definition; not imported here so that argument errors and
# --help stay torch-free; tests/test_sample_cli.py checks they agree)
CHUNK_FRAMES = 16
MAX_RESULTS = 10_000  # result files per run; each is at least a GLB
__all__ = ["SampleError", "main", "run", "build_parser", "resolve_device"]


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, exit 2 (argparse's default adds the usage)
        print(f"{PROG}: error: {message}", file=sys.stderr)
        raise SystemExit(2)


class _Help(argparse.ArgumentDefaultsHelpFormatter):
    def _get_help_string(self, action):  # defaults that say something only (not None / False)
        if action.default is None or action.default is False:
            return action.help
        return super()._get_help_string(action)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog=PROG, description="static mesh + text prompt -> animated mesh (SGTT + DyMeshVAE-Flex)",
                formatter_class=_Help)
    p.add_argument("--bundle", required=True, help="SGTT bundle folder (holds or names its VAE bundle)")
    p.add_argument("--mesh", required=True, help="input mesh: .glb .gltf .obj .ply .off .stl")
    p.add_argument("--prompt", action="append", required=True,
                   help="text prompt; repeat for several prompts in one batched run")
    p.add_argument("--frames", default="64", help="number of frames T (whole number >= 1; "
                   "ceil(T/16) chunks are sampled and the first T frames kept)")
    p.add_argument("--out", required=True, help="output file (.glb / .npz / .obj) or folder (obj)")
    p.add_argument("--format", choices=FORMATS, default=None,
                   help="output format (default: from --out's suffix)")
    p.add_argument("--seed", type=int, default=0, help="noise seed (the same seed gives the same result)")
    p.add_argument("--guidance", type=float, default=None,
                   help=f"classifier-free guidance scale (0 to {MAX_GUIDANCE:g}; default: the bundle's, recorded "
                        f"at export from its training config; {DEFAULT_GUIDANCE:g}, the paper's, without the record)")
    p.add_argument("--guidance-max-t", type=float, default=None,
                   help="guidance only for flow times t <= this (t = 1: noise, 0: the result; 1 = every step, as "
                        "the paper; default: the bundle's, else 1): no guidance on the noisiest steps keeps "
                        "meshes whole")
    p.add_argument("--rigidity", type=float, default=None,
                   help=f"move each decoded frame to the nearest locally rigid deformation of the input (ARAP, "
                        f"amm_lightning/arap.py; 0: the decoder's output, as the paper; up to {MAX_RIGIDITY:g}; default: "
                        f"the bundle's, else 0): keeps torn edges and crumpled faces out, and resists swelling too")
    p.add_argument("--steps", type=int, default=DEFAULT_STEPS,
                   help=f"ODE steps (paper: 64; {DEFAULT_STEPS} Euler steps match its quality at a quarter "
                        f"of the time, bench/solver_table.py; at most {MAX_STEPS})")
    p.add_argument("--sampler", choices=("euler", "midpoint", "heun"), default="euler", help="ODE solver")
    p.add_argument("--num-samples", type=int, default=1, help="samples per prompt")
    p.add_argument("--device", default="cpu", help="cpu, cuda, cuda:1, mps")
    p.add_argument("--fps", type=float, default=30.0, help=f"playback rate of the GLB (data: 30; at most {MAX_FPS:g})")
    p.add_argument("--interpolation", choices=("linear", "step"), default="linear",
                   help="GLB morph-weight interpolation between frames")
    p.add_argument("--vae-bundle", default=None, help="override the VAE bundle the SGTT bundle names")
    p.add_argument("--preview", default=None, help="also render out.gif (or out.mp4 with "
                   "imageio-ffmpeg installed) + a PNG contact sheet, input next to generation")
    p.add_argument("--preview-size", type=int, default=256, help="pixels per preview panel")
    p.add_argument("--memory-limit", type=float, default=DEFAULT_MEMORY_LIMIT_GIB, metavar="GIB",
                   help="refuse requests whose estimated working memory is larger (GiB)")
    p.add_argument("--no-metrics", action="store_true", help="skip the generation metrics")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bars and no progress lines")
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
    from amm_lightning.sampling import output_paths as paths

    return paths(out, num_prompts, num_samples)


def check_args(args: argparse.Namespace) -> dict[str, Any]:
    """Every argument, before anything is read: -> {prompts, frames, format, device}."""
    from amm_lightning.render import PREVIEW_SUFFIXES

    prompts = check_prompts(args.prompt)
    num_frames = parse_frames(args.frames)
    check_number("--num-samples", args.num_samples, 1, MAX_RESULTS, integer=True)
    if len(prompts) * args.num_samples > MAX_RESULTS:
        raise SampleError(f"{len(prompts)} prompt(s) x --num-samples {args.num_samples} = "
                          f"{len(prompts) * args.num_samples} results; at most {MAX_RESULTS} per run")
    check_number("--steps", args.steps, 1, MAX_STEPS, integer=True)
    if args.guidance is not None:
        check_number("--guidance", args.guidance, 0.0, MAX_GUIDANCE)
    if args.guidance_max_t is not None:
        check_number("--guidance-max-t", args.guidance_max_t, 0.0, 1.0)
    if args.rigidity is not None:
        check_number("--rigidity", args.rigidity, 0.0, MAX_RIGIDITY)
    check_number("--seed", args.seed, 0, MAX_SEED, integer=True)
    check_number("--fps", args.fps, 1e-3, MAX_FPS)
    check_number("--memory-limit", args.memory_limit, 1e-3, 1e6)
    fmt = output_format(args.out, args.format)
    if args.preview is not None:
        if Path(args.preview).suffix.lower() not in PREVIEW_SUFFIXES:
            raise SampleError(f"--preview {args.preview}: must end in .gif or .mp4")
        check_number("--preview-size", args.preview_size, MIN_PREVIEW_SIZE, MAX_PREVIEW_SIZE, integer=True)
        check_cost({"preview": preview_bytes(num_frames, args.preview_size)}, args.memory_limit,
                   f"--preview-size {args.preview_size} for {num_frames} frames", "--memory-limit")
    device = resolve_device(args.device)
    return {"prompts": prompts, "frames": num_frames, "format": fmt, "device": device}


# ----------------------------------------------------------------------------- output paths

def _obj_frame_clash(out: Path, num_frames: int, inputs: list[tuple[str, Path]]) -> None:
    """OBJ frames are OUT_0000.obj ... (or OUT/frame_0000.obj): refuse one that is an input,
    without listing up to --frames paths."""
    folder, pattern = (out.parent, rf"{re.escape(out.stem)}_(\d{{4,}})\.obj") if out.suffix.lower() == ".obj" \
        else (out, r"frame_(\d{4,})\.obj")
    for flag, src in inputs:
        m = re.fullmatch(pattern, src.name)
        if m and int(m.group(1)) < num_frames and os.path.realpath(src.parent) == os.path.realpath(folder):
            raise SampleError(f"--out {out}: frame {src.name} would overwrite the input {flag} {src}")


def plan_outputs(args, fmt: str, num_prompts: int, num_frames: int) -> None:
    """Refuse outputs that resolve to an input (mesh, its glTF resources, the bundle and its
    VAE folders), lie under a file, cannot be written, or collide with each other."""
    from amm_lightning.io.mesh_input import gltf_resources
    from amm_lightning.io.output_paths import OutputPathError, check_outputs

    mesh = Path(args.mesh)
    inputs = [("--mesh", mesh)] + [("--mesh", r) for r in gltf_resources(mesh)]
    dirs = [("--bundle", Path(args.bundle))]
    if args.vae_bundle:
        dirs.append(("--vae-bundle", Path(args.vae_bundle)))
    ref = _recorded_vae(Path(args.bundle))
    if ref is not None:
        dirs.append(("--bundle's VAE", ref))
    results = output_paths(args.out, fmt, num_prompts, args.num_samples)
    outputs = [("--out", p, "dir" if fmt == "obj" and not p.suffix else "file") for p in results]
    if fmt == "obj":
        for p in results:
            _obj_frame_clash(p, num_frames, inputs)
    if args.preview is not None:
        from amm_lightning.render.preview import contact_sheet_path

        for p in output_paths(args.preview, "", num_prompts, args.num_samples):
            outputs += [("--preview", p, "file"), ("--preview", contact_sheet_path(p), "file")]
    if not args.no_metrics:
        out = Path(args.out)
        outputs.append(("--out", out.with_name(out.stem + "_metrics.json"), "file"))
    try:
        check_outputs(outputs, inputs, dirs)
    except OutputPathError as e:
        raise SampleError(str(e)) from None


def _recorded_vae(bundle: Path) -> Path | None:
    """The VAE folder an SGTT bundle's config.json names outside the bundle (or None)."""
    try:
        ref = json.loads((bundle / "config.json").read_text()).get("vae_bundle") or {}
        path = Path(ref["path"])
    except (OSError, ValueError, AttributeError, KeyError, TypeError):
        return None  # a broken config is refused, one line, when the bundle is loaded
    return path if path.is_absolute() else None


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


def _say(args, msg: str) -> None:
    if not args.quiet:
        print(msg, flush=True)


def _load(args, checked: dict, timings: dict):
    """Mesh, then the Animator (bundle), then the memory check of the whole request."""
    from amm_lightning.animator import Animator
    from amm_lightning.io import load_static_mesh

    t = time.perf_counter()
    mesh = load_static_mesh(args.mesh)
    _say(args, f"mesh: {args.mesh}: {len(mesh.vertices)} vertices / {len(mesh.faces)} faces after welding "
               f"({mesh.info['raw_vertices']} in the file, {mesh.info['parts']} part(s))")
    timings["load_mesh"] = time.perf_counter() - t
    t = time.perf_counter()
    animator = Animator.from_bundle(args.bundle, checked["device"], args.vae_bundle, args.memory_limit)
    timings["load_bundle"] = time.perf_counter() - t
    results = len(checked["prompts"]) * args.num_samples
    args.rigidity = resolve_rigidity(animator.sampling, args.rigidity)  # the bundle's where not given
    need = check_cost(animator.estimate(mesh, checked["frames"], results, args.rigidity), args.memory_limit,
                      f"{args.mesh}: {len(mesh.vertices)} vertices x {checked['frames']} frames x "
                      f"{results} result(s)", "--memory-limit")
    _say(args, f"bundle: {args.bundle} (text encoder {animator.text_encoder.name}); "
               f"estimated working memory {need / 2 ** 30:.2f} GiB (limit {args.memory_limit:g})")
    for i, n in animator.truncated_prompts(checked["prompts"]):
        print(f"{PROG}: warning: --prompt {i + 1} is {len(checked['prompts'][i])} characters ({n} tokens); "
              f"the text encoder reads the first {animator.text_encoder.max_length} tokens, the rest is ignored",
              file=sys.stderr)
    return mesh, animator


def _write_all(args, fmt: str, anim, written, timings: dict) -> list[dict]:
    """Each result's file(s), preview and metrics; every file created is recorded in ``written``."""
    paths = anim.paths(args.out)
    previews = anim.paths(args.preview) if args.preview else [None] * len(paths)
    results, t_write, t_preview, t_metrics = [], 0.0, 0.0, 0.0
    for k, (path, preview) in enumerate(zip(paths, previews)):
        prompt, frames = anim.prompt(k), anim.frames(k)
        entry: dict[str, Any] = {"prompt": prompt, "sample": k % args.num_samples,
                                 "seed": args.seed, "frames": len(frames)}
        t = time.perf_counter()
        written.make_parent(path / "x" if fmt == "obj" and not path.suffix else path)
        entry["outputs"] = [str(p) for p in write_output(path, fmt, anim.mesh, frames, args.fps,
                                                         args.interpolation, prompt)]
        written.add(entry["outputs"])
        t_write += time.perf_counter() - t
        if preview is not None:
            from amm_lightning.render import render_comparison, write_preview

            t = time.perf_counter()
            written.make_parent(preview)
            rest = np.broadcast_to(anim.mesh.vertices, frames.shape)
            video = render_comparison([("input", rest), (prompt[:40], frames)], anim.faces,
                                      size=args.preview_size)
            entry["preview"] = [str(p) for p in write_preview(preview, video, fps=min(args.fps, 30.0))]
            written.add(entry["preview"])
            t_preview += time.perf_counter() - t
        if not args.no_metrics:
            from amm_lightning.modules.generation_metrics import generation_metrics

            t = time.perf_counter()
            entry["metrics"] = generation_metrics(frames, anim.faces, rest=anim.mesh.vertices)
            t_metrics += time.perf_counter() - t
        results.append(entry)
    timings.update(write=t_write, preview=t_preview, metrics=t_metrics)
    return results


def run(args: argparse.Namespace) -> dict[str, Any]:
    """The command behind main(): check -> Animator -> save; returns a summary (paths, timings,
    metrics). Files written before a failure are removed again."""
    from amm_lightning.io.output_paths import WrittenFiles

    t_start = time.perf_counter()
    timings: dict[str, float] = {}
    checked = check_args(args)
    prompts, num_frames, fmt = checked["prompts"], checked["frames"], checked["format"]
    plan_outputs(args, fmt, len(prompts), num_frames)
    chunks, sampled = chunk_plan(num_frames)
    if sampled != num_frames:
        _say(args, f"frames: {num_frames} is not a multiple of {CHUNK_FRAMES}: sampling {chunks} chunks "
                   f"({sampled} frames) and keeping the first {num_frames}")
    mesh, animator = _load(args, checked, timings)
    # the bundle's default guidance where the flags are not given (recorded in the summary)
    args.guidance, args.guidance_max_t = resolve_guidance(animator.sampling, args.guidance, args.guidance_max_t)

    stages = StageTimer()
    stages.wrap(animator.vae, "encode_shape", "encode")
    stages.wrap(animator.vae, "decode", "decode")
    stages.wrap(animator.sgtt, "forward", "flow")
    animator.text_encoder = stages.wrap_encoder(animator.text_encoder)
    progress = not args.quiet and sys.stderr.isatty()
    t = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PromptTruncatedWarning)  # said above, as a warning line
        anim = animator(mesh, prompts, num_frames=num_frames, num_steps=args.steps, guidance=args.guidance,
                        guidance_max_t=args.guidance_max_t, seed=args.seed, num_samples=args.num_samples,
                        sampler=args.sampler, progress=progress, rigidity=args.rigidity)
    timings["animate"] = time.perf_counter() - t
    timings.update({f"animate.{k}": v for k, v in stages.seconds.items()})
    _say(args, f"animated: {len(prompts)} prompt(s) x {args.num_samples} sample(s), {num_frames} frames, "
               f"{args.steps} {args.sampler} steps, guidance {args.guidance:g} (t <= {args.guidance_max_t:g}), "
               f"ARAP rigidity {args.rigidity:g}{'' if args.rigidity else ' (off)'} in {timings['animate']:.1f} s")

    written = WrittenFiles()
    try:
        results = _write_all(args, fmt, anim, written, timings)
        summary = _summary(args, fmt, results, timings, written)
    except BaseException:
        written.remove()
        raise
    timings["total"] = time.perf_counter() - t_start
    for r in results:
        _say(args, f"wrote {', '.join(r['outputs'][:2])}{' ...' if len(r['outputs']) > 2 else ''}"
                   + (f"; preview {', '.join(r['preview'])}" if "preview" in r else ""))
    if "metrics_file" in summary:
        _say(args, f"metrics: {summary['metrics_file']}")
    _say(args, "time: " + ", ".join(f"{k} {v:.2f} s" for k, v in timings.items()))
    return summary


def _summary(args, fmt: str, results: list[dict], timings: dict, written) -> dict[str, Any]:
    summary = {"mesh": str(args.mesh), "bundle": str(args.bundle), "format": fmt,
               "steps": args.steps, "guidance": args.guidance, "guidance_max_t": args.guidance_max_t,
               "sampler": args.sampler, "rigidity": args.rigidity,
               "fps": args.fps, "results": results, "timings_s": timings}
    if not args.no_metrics:
        from amm_lightning.modules.generation_metrics import (PAPER_REFERENCE, format_table,
                                                              mean_metrics)

        summary["metrics_mean"] = mean_metrics([r["metrics"] for r in results])
        summary["paper_reference"] = PAPER_REFERENCE
        _say(args, format_table(summary["metrics_mean"]))
        metrics_path = Path(args.out)
        metrics_path = metrics_path.with_name(metrics_path.stem + "_metrics.json")
        written.make_parent(metrics_path)
        tmp = metrics_path.with_name(metrics_path.name + ".tmp")
        tmp.write_text(json.dumps(summary, indent=2))
        os.replace(tmp, metrics_path)
        written.add([metrics_path])
        summary["metrics_file"] = str(metrics_path)
    return summary


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    print(f"{PROG}: warning: {' '.join(str(message).split())}", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from amm_lightning.bundles import BundleError
    from amm_lightning.io import MeshInputError
    from amm_lightning.render import PreviewError

    try:
        with warnings.catch_warnings():
            warnings.showwarning = _show_warning
            run(args)
    except (SampleError, BundleError, MeshInputError, PreviewError) as e:
        if args.debug:
            raise
        print(f"{PROG}: error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    except MemoryError:
        if args.debug:
            raise
        print(f"{PROG}: error: out of memory although the estimate was under --memory-limit "
              f"{args.memory_limit:g} GiB; ask for fewer frames, samples or a smaller preview", file=sys.stderr)
        return 2
    return 0


def cli() -> int:
    """The console entry (``amm-sample``, ``python -m``): ``main`` and then ``gc.freeze()``.
    Python's last garbage collection at exit walks every object torch's import made (0.6 s of
    the alien's ~5 s here); frozen, it skips them. Only where the process ends next: the objects
    frozen are never collected, so library and test callers use ``main``."""
    import gc

    code = main()
    gc.freeze()
    return code


if __name__ == "__main__":
    sys.exit(cli())
