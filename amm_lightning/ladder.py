"""Reconstruction ladder: is a VAE fit to generate through? (issue 17)

A fixed family of ground-truth motions is applied to any static meshes, at 16, 32 and 64
frames; each clip goes through the same normalisation as training data (data_prep's
window rule: centre on the frame-0 centroid, scale so every frame fits [-0.5, 0.5]^3),
is reconstructed with the posterior mean, and scored next to the static rest-pose
baseline (predict frame 0 for every frame):

    python -m amm_lightning.ladder --bundle exports/vae_tiny --mesh static/alien.glb [more ...]
        [--frames 16 32 64] [--motions hop spin_y ...] [--out DIR] [--json out.json]

Per (motion, frames): AVE, static AVE, their ratio, rho_abn^2 of the reconstruction
against the ground truth frame by frame (the paper's VAE metric), and rho_abn^2 of the
reconstruction and of the ground truth against the rest pose (a rigid motion has 0: a
reconstruction above it tears or crumples the mesh). ``--out`` writes one contact sheet per
(mesh, motion, frames): ground truth | reconstruction, 8 evenly spaced frames.

The motions are written in the rest pose's own frame (y up, as glTF), with the mesh scaled
so its widest axis spans 1, and run at one speed: a cycle spans 32 frames (about 1 s at
30 fps) whatever the clip length; sway/bend/twist/wave are data_prep.synthetic's procedural
motions, the rest are defined here.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch

from amm_lightning.geometry import one_ring_edges, vertex_normals_np
from data_prep.synthetic import axis_rotation

# ---------------------------------------------------------------- the motions

MotionFn = Callable[[np.ndarray, np.ndarray], np.ndarray]  # rest (N, 3), u (T,) in [0, 1] -> (T, N, 3)


def translate(axis: int, distance: float = 0.4) -> MotionFn:
    """Out and back along one axis, ``distance`` x the mesh's extent on that axis (at least
    0.2 of its widest extent, so a flat mesh still moves)."""
    def motion(v, u):
        ext = max(float(np.ptp(v[:, axis])), 0.2 * float(np.ptp(v, axis=0).max()))
        d = np.zeros((len(u), 1, 3))
        d[:, 0, axis] = distance * ext * np.sin(np.pi * u)
        return v[None] + d
    return motion


def hop(v, u, height: float = 0.4, hops: int = 2):
    """``hops`` vertical hops of ``height`` x the mesh's height (rigid)."""
    d = np.zeros((len(u), 1, 3))
    d[:, 0, 1] = height * float(np.ptp(v[:, 1])) * np.abs(np.sin(hops * np.pi * u))
    return v[None] + d


def rotate(axis: int, angle: float, progressive: bool) -> MotionFn:
    """Rigid rotation about the centroid: ``progressive`` turns from 0 to ``angle`` over the
    clip (a half turn: angle = pi); else it swings +-angle once."""
    def motion(v, u):
        a = angle * u if progressive else angle * np.sin(2 * np.pi * u)
        c = v.mean(0)
        return np.einsum("tij,nj->tni", axis_rotation(axis, a), v - c) + c
    return motion


def stretch(v, u, amount: float = 0.3):
    """Non-rigid: stretch along y by 1 + amount sin, squeeze x and z to keep the volume."""
    s = 1.0 + amount * np.sin(2 * np.pi * u)  # (T,)
    c = v.mean(0)
    scale = np.stack([1 / np.sqrt(s), s, 1 / np.sqrt(s)], -1)  # (T, 3)
    return c + (v - c)[None] * scale[:, None, :]


def procedural(name: str, amp: float = 0.8) -> MotionFn:
    """data_prep.synthetic's motion ``name``, one cycle over the clip."""
    from data_prep.synthetic import animate

    def motion(v, u):
        return animate(name, v, np.zeros(len(v), int), u, amp, 1.0, "mesh")
    return motion


MOTIONS: dict[str, MotionFn] = {
    "translate_x": translate(0), "translate_y": translate(1), "translate_z": translate(2),
    "hop": hop,
    "rotate_x_small": rotate(0, math.radians(30), False),
    "rotate_y_small": rotate(1, math.radians(30), False),
    "rotate_z_small": rotate(2, math.radians(30), False),
    "rotate_x_half": rotate(0, math.pi, True),
    "spin_y": rotate(1, math.pi, True),  # a half turn about the vertical axis
    "rotate_z_half": rotate(2, math.pi, True),
    "sway": procedural("sway"), "bend": procedural("bend"), "twist": procedural("twist"),
    "wave": procedural("wave"), "stretch": stretch,
}
RIGID = frozenset(k for k in MOTIONS if k.startswith(("translate", "rotate", "spin")) or k in ("hop", "sway"))
DEFAULT_FRAMES = (16, 32, 64)
CYCLE_FRAMES = 32  # one cycle of every motion: about 1 s at 30 fps


def motion_clip(name: str, rest: np.ndarray, frames: int) -> np.ndarray:
    """Ground-truth clip (T, N, 3) float64 of motion ``name`` on a rest pose (N, 3).

    Every motion runs at one speed whatever the clip length: its cycle (a half turn, two
    hops, one swing) spans CYCLE_FRAMES frames, so a 16-frame clip shows half of it and a
    64-frame one two cycles. (Stretching one cycle over any length would make the 16-frame
    rungs twice as fast as anything in the training data, and the 64-frame ones half as fast.)"""
    if name not in MOTIONS:
        raise ValueError(f"unknown motion {name!r}; choose from {', '.join(MOTIONS)}")
    u = np.arange(int(frames)) / (CYCLE_FRAMES - 1)
    rest = np.asarray(rest, np.float64)
    clip = MOTIONS[name](rest, u)
    # frame 0 is the given mesh (synthetic's wave starts displaced): the displacement is relative to it
    return clip + (rest - clip[0])[None]


# ---------------------------------------------------------------- one reconstruction

@dataclass
class Rung:
    mesh: str
    motion: str
    frames: int
    ave: float
    static_ave: float
    rho2_rec: float  # rho_abn^2 of the reconstruction vs the ground truth, frame by frame
    rho2_rest_rec: float  # rho_abn^2 of the reconstruction vs the rest pose
    rho2_rest_gt: float  # the same for the ground truth (0 for a rigid motion)
    sheet: str | None = None

    @property
    def ratio(self) -> float:
        return self.ave / self.static_ave if self.static_ave > 0 else float("nan")


NORMALISE = ("prep", "rest")


def clip_batch(clip: np.ndarray, faces: np.ndarray, key: str = "ladder", normalise: str = "prep") -> dict:
    """A ground-truth clip (T, N, 3) -> the collated batch of one sample, normalised as
    data_prep normalises a window ("prep": the coordinates a VAE trains in by default) or,
    with "rest", re-scaled by its first frame as sampling normalises the static mesh it is
    given (geometry.rest_normalise: the coordinates the VAE decodes generated motion in)."""
    from amm_lightning.data.collate import LoaderSample, collate_samples
    from amm_lightning.geometry import rest_normalise
    from data_prep.process import normalise as prep_normalise
    from data_prep.schema import num_chunks

    if normalise not in NORMALISE:
        raise ValueError(f"normalise must be one of {NORMALISE}, got {normalise!r}")
    v, center, scale = prep_normalise(np.asarray(clip, np.float64))
    if normalise == "rest":
        v, center, scale = rest_normalise(v, center, scale)
    f = np.asarray(faces, np.int64)
    sample = LoaderSample(key=key, vertices=v, faces=f, edges=one_ring_edges(f, v.shape[1]),
                          normals=vertex_normals_np(v[0], f).astype(np.float32), caption="",
                          center=center.astype(np.float32), scale=float(scale), num_chunks=num_chunks(len(v)))
    return collate_samples([sample])


@torch.no_grad()
def reconstruct_clip(net: torch.nn.Module, batch: dict) -> torch.Tensor:
    """The posterior-mean reconstruction (1, T, N, 3) of a one-sample batch."""
    from amm_lightning.models.vae_batch import run_vae

    return run_vae(net, batch, sample_posterior=False).vertices_rec.float()


def score(pred: torch.Tensor, batch: dict) -> dict[str, float]:
    from amm_lightning.modules.generation_metrics import rho_abn_vs_rest
    from amm_lightning.modules.metrics import reconstruction_metrics

    m = reconstruction_metrics(pred, batch, taus=(2.0,))
    t = int(batch["frame_mask"][0].sum())
    gt = batch["vertices"][0, :t].double().numpy()
    rec = pred[0, :t].double().numpy()
    faces = batch["faces"][0].numpy()
    return {"ave": float(m["ave"][0]), "static_ave": float(m["static_ave"][0]),
            "rho2_rec": float(m["rho_abn_2"][0]),
            "rho2_rest_rec": rho_abn_vs_rest(rec, gt[0], faces),
            "rho2_rest_gt": rho_abn_vs_rest(gt, gt[0], faces)}


def write_sheet(path: Path, gt: np.ndarray, rec: np.ndarray, faces: np.ndarray, size: int = 160) -> Path:
    """Contact sheet of 8 evenly spaced frames, ground truth | reconstruction per cell."""
    from amm_lightning.render.preview import contact_sheet, render_comparison, write_png

    pick = np.unique(np.linspace(0, len(gt) - 1, min(len(gt), 8)).round().astype(int))
    frames = render_comparison([("ground truth", gt[pick]), ("reconstruction", rec[pick])], faces, size=size)
    return write_png(path, contact_sheet(frames, max_frames=len(pick), columns=4, frame_ids=pick))


# ---------------------------------------------------------------- the ladder

def run_ladder(net: torch.nn.Module, meshes: Sequence[tuple[str, np.ndarray, np.ndarray]],
               motions: Sequence[str] = tuple(MOTIONS), frames: Sequence[int] = DEFAULT_FRAMES,
               out_dir: str | Path | None = None, sheet_size: int = 160,
               progress: Callable[[str], None] | None = None, normalise: str = "prep") -> list[Rung]:
    """Every (mesh, motion, frames): ground truth -> reconstruction -> Rung. ``meshes``:
    (name, rest vertices (N, 3), faces (M, 3)), rest poses in any coordinates."""
    from amm_lightning.animate import normalise_rest

    net.eval()
    out = Path(out_dir) if out_dir is not None else None
    rungs = []
    for name, verts, faces in meshes:
        rest, _, _ = normalise_rest(verts)  # widest axis spans 1, so the motions' sizes mean the same
        for motion in motions:
            for T in frames:
                batch = clip_batch(motion_clip(motion, rest, T), faces, key=f"{name}/{motion}/{T}",
                                   normalise=normalise)
                pred = reconstruct_clip(net, batch)
                r = Rung(name, motion, int(T), **score(pred, batch))
                if out is not None:
                    stem = f"{Path(name).stem}_{motion}_{T}f"
                    r.sheet = str(write_sheet(out / f"{stem}_sheet.png", batch["vertices"][0].numpy(),
                                              pred[0].numpy(), faces, sheet_size))
                rungs.append(r)
                if progress is not None:
                    progress(f"{name} {motion} {T}f: AVE {r.ave:.4f} = {r.ratio:.2f} x static")
    return rungs


def summary(rungs: Sequence[Rung]) -> dict[str, dict[str, float]]:
    """Per motion, averaged over meshes and frame counts (each clip weighs the same)."""
    out: dict[str, dict[str, float]] = {}
    for motion in dict.fromkeys(r.motion for r in rungs):
        rows = [r for r in rungs if r.motion == motion]
        mean = {k: float(np.mean([getattr(r, k) for r in rows]))
                for k in ("ave", "static_ave", "rho2_rec", "rho2_rest_rec", "rho2_rest_gt")}
        mean["ratio"] = float(np.mean([r.ratio for r in rows]))
        mean["worst_ratio"] = float(max(r.ratio for r in rows))
        out[motion] = mean
    if rungs:
        out["all"] = {k: float(np.mean([v[k] for m, v in out.items()])) for k in next(iter(out.values()))}
        out["all"]["worst_ratio"] = float(max(r.ratio for r in rungs))
    return out


def format_table(rungs: Sequence[Rung]) -> str:
    rows = summary(rungs)
    head = (f"{'motion':<16}{'AVE':>9}{'static':>9}{'ratio':>7}{'worst':>7}"
            f"{'rho2 rec|gt':>13}{'rho2 rest: rec':>16}{'gt':>8}")
    lines = [head, "-" * len(head)]
    for motion, m in rows.items():
        lines.append(f"{motion:<16}{m['ave']:>9.4f}{m['static_ave']:>9.4f}{m['ratio']:>7.2f}"
                     f"{m['worst_ratio']:>7.2f}{m['rho2_rec']:>13.4f}{m['rho2_rest_rec']:>16.4f}"
                     f"{m['rho2_rest_gt']:>8.4f}")
    return "\n".join(lines)


def load_meshes(paths: Sequence[str]) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """Static mesh files (anything amm-sample reads), welded as data_prep welds."""
    from amm_lightning.io.mesh_input import load_static_mesh

    out = []
    for p in paths:
        m = load_static_mesh(p)
        out.append((Path(p).name, m.vertices, m.faces))
    return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="amm-ladder", formatter_class=argparse.ArgumentDefaultsHelpFormatter,
                                description="Reconstruct a fixed family of motions applied to static meshes "
                                            "with a VAE bundle: AVE next to the static baseline per motion.")
    p.add_argument("--bundle", required=True, help="exported VAE bundle folder (amm-export)")
    p.add_argument("--mesh", nargs="+", required=True, help="static mesh files (.glb/.gltf/.obj/.ply/...)")
    p.add_argument("--frames", nargs="+", type=int, default=list(DEFAULT_FRAMES), help="clip lengths")
    p.add_argument("--motions", nargs="+", default=list(MOTIONS), choices=list(MOTIONS), metavar="MOTION",
                   help=f"motions to run ({', '.join(MOTIONS)})")
    p.add_argument("--normalise", default="prep", choices=NORMALISE,
                   help="coordinates of the clips: prep = data_prep's window rule (VAE training), "
                        "rest = scaled by the rest pose (as sampling decodes generated motion)")
    p.add_argument("--out", default=None, help="folder for the contact sheets (ground truth | reconstruction)")
    p.add_argument("--json", default=None, help="write every rung and the summary as JSON")
    p.add_argument("--sheet-size", type=int, default=160, help="pixels per panel of a contact sheet")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--debug", action="store_true", help="show tracebacks of refused bundles")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    prog = "amm-ladder"
    for f in args.frames:
        if not 2 <= f <= 1024:
            print(f"{prog}: error: --frames {f}: must be between 2 and 1024", file=sys.stderr)
            return 2
    if not 16 <= args.sheet_size <= 1024:
        print(f"{prog}: error: --sheet-size {args.sheet_size}: must be between 16 and 1024", file=sys.stderr)
        return 2
    if args.threads:
        torch.set_num_threads(args.threads)
    from amm_lightning.bundles import cli_errors, load_bundle
    from amm_lightning.io.mesh_input import MeshInputError

    with cli_errors(prog, args.debug):
        net = load_bundle(args.bundle).net
    try:
        meshes = load_meshes(args.mesh)
    except (MeshInputError, OSError) as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    rungs = run_ladder(net, meshes, args.motions, args.frames, args.out, args.sheet_size,
                       progress=lambda s: print(s, file=sys.stderr), normalise=args.normalise)
    print(format_table(rungs))
    if args.json:
        doc = {"bundle": str(args.bundle), "meshes": [m[0] for m in meshes], "normalise": args.normalise,
               "rungs": [dict(vars(r), ratio=r.ratio) for r in rungs], "summary": summary(rungs)}
        Path(args.json).write_text(json.dumps(doc, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
