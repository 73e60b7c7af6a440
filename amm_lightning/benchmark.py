"""Text-alignment benchmark of an SGTT bundle on meshes no split trained on:

    python -m amm_lightning.benchmark --bundle exports/sgtt_tiny [--out DIR] [--frames 32]

Held-out meshes: the repository's static meshes (``--static-dir``, default
../shared/data/real/static) and procedural shapes (data_prep.synthetic) at resolutions the
synthetic clip generator never draws, in their own coordinates (y up). For every motion word
of the demo vocabulary (data_prep.synthetic.MOTIONS) the prompt is a paraphrase that is not
one of the training captions. Each generated motion is classified by its nearest ground-truth
motion of that mesh over all words (the procedural motion applied to the mesh; mean per-vertex
L2 between relative trajectories in the rest pose's unit-cube coordinates): accuracy (chance
1 / #words) and the confusion matrix. A word's ground truth is its motion family
(``motion_family``): the amplitudes, frequencies and starting phases a training window of that
word may have, each relative to its first frame, so a jump at another tempo or starting
mid-hop is still a jump. Also printed: the strict reading, one instance per word (amplitude 0.8,
frequency 1, phase 0; a motion out of phase with it is nearer the smallest motion, "wave"), and
that "up to a global rotation" (Kabsch-aligned; a diagnostic for data whose clips are turned in
3-D, ``data_prep --synthetic-orientation any``).
Printed next to the ground-truth and static rows: AMD, rho_abn^2, LRE, SIR
(modules/generation_metrics.py), the chunk-boundary continuity (how close to the rest pose
the motion comes at frames 16, 32, ...) and, per word, the centre lift and the turn about the
vertical axis. One contact sheet per (mesh, word): ground truth | generated.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from amm_lightning.sampling import SampleError, resolve_guidance, resolve_rigidity
from data_prep.synthetic import CAPTIONS, MOTIONS, OBJECT_NAMES, animate as synth_motion, make_shape

FPS, AMP, FREQ = 30.0, 0.8, 1.0  # the middle of data_prep.synthetic's amplitude / frequency draws
# a word's motion family: the amplitudes and frequencies data_prep.synthetic draws (0.6-1.0,
# 0.6-1.4) and where in its cycle a training window may start (a quarter period apart)
FAMILY_AMPS, FAMILY_FREQS, FAMILY_PHASES = (0.6, 0.8, 1.0), (0.6, 1.0, 1.4), (0.0, 0.25, 0.5, 0.75)
CHUNK = 16
# resolutions data_prep.synthetic.clip_spec never draws (it picks from 3, 4, 6, 8, 12, 16, 24, 32)
HELD_OUT_SHAPES = (("sphere", 10), ("box", 5), ("cylinder", 10), ("torus", 7), ("figure", 5), ("limb", 5),
                   ("flag", 10))
# the diagnostic reading (--training-shapes): the same seven shapes at resolutions it does draw
TRAINING_SHAPES = (("sphere", 8), ("box", 4), ("cylinder", 8), ("torus", 8), ("figure", 4), ("limb", 4), ("flag", 8))
STATIC_MESHES = ("alien", "dragon")
# one paraphrase per word, none of them a training caption (tests/generator/test_benchmark.py)
PARAPHRASES = {
    "jump": "the {obj} springs upward again and again",
    "spin": "the {obj} whirls round and round on the spot",
    "sway": "the {obj} leans to the left, then to the right",
    "bend": "the {obj} folds forward and straightens up again",
    "twist": "the {obj} screws its top half one way and back",
    "wave": "ripples travel along the {obj}",
    "pulse": "the {obj} swells up and shrinks back",
    "walk": "the {obj} strides on the spot without moving forward",
    "flap": "the {obj} beats its sides like a flying bird",
}
# a second held-out set (--prompt-set check), written later, so a change judged on the first one can be
# checked on prompts it was not judged on; no training caption shares its key words either
PARAPHRASES_CHECK = {
    "jump": "the {obj} bobs into the air and drops back down",
    "spin": "the {obj} twirls about its centre line",
    "sway": "the {obj} totters from one side to the other",
    "bend": "the {obj} stoops low and comes back up",
    "twist": "the {obj} wrenches its two ends in opposite ways",
    "wave": "a rolling swell moves through the {obj}",
    "pulse": "the {obj} puffs up and goes small again",
    "walk": "the {obj} plods along in place",
    "flap": "the {obj} moves its sides like a bat's wings",
}
PROMPT_SETS = {"paraphrases": PARAPHRASES, "check": PARAPHRASES_CHECK}
METRIC_KEYS = ("amd", "rho_abn2", "lre", "sir", "sir_faces")


class BenchmarkError(ValueError):
    """A bad argument of the benchmark (one line; the CLI exits 2)."""


def training_captions() -> set[str]:
    """Every caption data_prep.synthetic can write (all templates x object names), lower case."""
    return {t.format(obj=o).lower() for temps in CAPTIONS.values() for t in temps
            for names in OBJECT_NAMES.values() for o in names}


def prompt_for(word: str, obj: str, training_caption: bool = False, prompt_set: str = "paraphrases") -> str:
    """The held-out paraphrase of PROMPT_SETS[prompt_set], or (diagnostic) the word's first training caption."""
    return (CAPTIONS[word][0] if training_caption else PROMPT_SETS[prompt_set][word]).format(obj=obj)


# ------------------------------------------------------------------------------- meshes

def held_out_meshes(static_dir: Path | None, names: list[str] | None = None, max_vertices: int | None = None,
                    log=None, training_shapes: bool = False) -> list[dict]:
    """[{name, obj, vertices (N, 3), faces (M, 3), labels (N,), kind}] (kind: the motion's
    shape argument: figure / limb / flag get their own motions, anything else the generic ones)."""
    meshes = []
    if static_dir is not None and not training_shapes:
        from amm_lightning.io.mesh_input import load_static_mesh

        for n in STATIC_MESHES:
            path = Path(static_dir) / f"{n}.glb"
            if path.is_file():
                m = load_static_mesh(path)
                meshes.append({"name": n, "obj": n, "vertices": np.asarray(m.vertices, np.float64),
                               "faces": np.asarray(m.faces, np.int64), "labels": np.zeros(len(m.vertices), int),
                               "kind": "mesh"})
    for shape, res in TRAINING_SHAPES if training_shapes else HELD_OUT_SHAPES:
        v, f, labels = make_shape(shape, res)
        v = v * 1.7 + np.array([0.4, -0.3, 0.2])  # own coordinates, still y up
        meshes.append({"name": f"{shape}{res}", "obj": OBJECT_NAMES[shape][0], "vertices": v,
                       "faces": np.asarray(f, np.int64), "labels": labels, "kind": shape})
    if names:
        unknown = set(names) - {m["name"] for m in meshes}
        if unknown:
            raise BenchmarkError(f"--meshes: unknown or missing mesh(es) {sorted(unknown)}; "
                                 f"have {[m['name'] for m in meshes]}")
        meshes = [m for m in meshes if m["name"] in names]
    if max_vertices is not None:
        for m in meshes:
            if len(m["vertices"]) > max_vertices and log is not None:
                log(f"[benchmark] skipping {m['name']}: {len(m['vertices'])} vertices > --max-vertices {max_vertices}")
        meshes = [m for m in meshes if len(m["vertices"]) <= max_vertices]
    return meshes


def ground_truth(mesh: dict, word: str, frames: int) -> np.ndarray:
    t = np.arange(frames) / FPS
    return synth_motion(word, mesh["vertices"], mesh["labels"], t, AMP, FREQ, mesh["kind"])


def motion_family(mesh: dict, word: str, frames: int):
    """Every instance of ``word`` the clip generator could give this mesh, as a training window
    sees it: amplitude x frequency x starting phase (FAMILY_*), each relative to its own first
    frame, in the rest pose's unit-cube coordinates: yields (T, N, 3), one at a time (the whole
    family of a large mesh would not fit in memory)."""
    rest = mesh["vertices"]
    for amp in FAMILY_AMPS:
        for freq in FAMILY_FREQS:
            for ph in FAMILY_PHASES:
                t = ph / freq + np.arange(frames) / FPS
                x = _normalised(synth_motion(word, rest, mesh["labels"], t, amp, freq, mesh["kind"]), rest)
                yield x - x[:1]


def family_distances(mesh: dict, rels: np.ndarray, words: list[str], frames: int) -> np.ndarray:
    """(Q, T, N, 3) relative motions -> (Q, len(words)): distance of each to the nearest
    instance of each word's motion family (each instance made once, for all Q)."""
    out = np.full((len(rels), len(words)), np.inf)
    for j, w in enumerate(words):
        for inst in motion_family(mesh, w, frames):
            out[:, j] = np.minimum(out[:, j], np.linalg.norm(rels - inst[None], axis=-1).mean(axis=(1, 2)))
    return out


# ----------------------------------------------------------------------------- measures

def _normalised(x: np.ndarray, rest: np.ndarray) -> np.ndarray:
    from amm_lightning.geometry import rest_pose_frame

    center, scale = rest_pose_frame(np.asarray(rest, np.float64))
    return (np.asarray(x, np.float64) - center) / scale


def relative(x: np.ndarray, rest: np.ndarray) -> np.ndarray:
    """Trajectories relative to the rest pose, in its unit-cube coordinates (T, N, 3)."""
    return _normalised(x, rest) - _normalised(rest, rest)[None]


def distance(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a - b, axis=-1).mean())


def aligned_distance(a: np.ndarray, b: np.ndarray) -> float:
    """distance after the global rotation R that best maps a's displacements onto b's."""
    A, B = a.reshape(-1, 3), b.reshape(-1, 3)
    u, _, vt = np.linalg.svd(A.T @ B)
    d = np.sign(np.linalg.det(u @ vt)) or 1.0
    r = u @ np.diag([1.0, 1.0, d]) @ vt
    return distance((A @ r).reshape(a.shape), b)


def boundary_continuity(rel: np.ndarray) -> dict[str, float]:
    """At the chunk boundaries t = 16, 32, ...: displacement from rest relative to the mean
    displacement ("return", ~0 = the motion goes back to the rest pose every chunk) and the
    step into the boundary frame relative to the mean step ("step", ~1 = smooth)."""
    T = rel.shape[0]
    bounds = [b for b in range(CHUNK, T, CHUNK)]
    if not bounds:
        return {"return": float("nan"), "step": float("nan")}
    disp = np.linalg.norm(rel, axis=-1).mean(-1)  # (T,)
    steps = np.linalg.norm(np.diff(rel, axis=0), axis=-1).mean(-1)  # (T-1,)
    return {"return": float(disp[bounds].mean() / max(disp[1:].mean(), 1e-12)),
            "step": float(steps[[b - 1 for b in bounds]].mean() / max(steps.mean(), 1e-12))}


def lift_and_turn(frames: np.ndarray, rest: np.ndarray) -> tuple[float, float]:
    """(max rise of the centroid / rest height, max |turn| about +y in degrees)."""
    x = np.asarray(frames, np.float64)
    height = max(float(np.ptp(rest[:, 1])), 1e-12)
    lift = float((x[:, :, 1].mean(1) - rest[:, 1].mean()).max() / height)
    p0 = (rest - rest.mean(0))[:, [0, 2]]
    angles = []
    for f in x:
        p = (f - f.mean(0))[:, [0, 2]]
        h = p0.T @ p  # 2D Kabsch: angle of the best rotation p0 -> p
        angles.append(np.arctan2(h[0, 1] - h[1, 0], h[0, 0] + h[1, 1]))
    turn = float(np.degrees(np.abs(np.unwrap(np.asarray(angles)))).max())
    return lift, turn


def text_retrieval_accuracy(encoder, objs: list[str], prompt_set: str = "paraphrases") -> float:
    """The text side's ceiling: the share of paraphrased prompts whose nearest training caption
    (cosine of the encoder's mean-pooled token states) is a caption of the same word."""
    from amm_lightning.models.text_encoder import sentence_embedding

    caps, cap_words = [], []
    for w in MOTIONS:
        for t in CAPTIONS[w]:
            for names in OBJECT_NAMES.values():
                caps += [t.format(obj=o) for o in names]
                cap_words += [w] * len(names)

    def pooled(texts):
        st = encoder(texts)
        return sentence_embedding(st.tokens, st.mask)

    cap_e = pooled(caps)
    hits = []
    for obj in objs:
        sim = pooled([prompt_for(w, obj, prompt_set=prompt_set) for w in MOTIONS]) @ cap_e.T
        hits += [cap_words[int(j)] == w for w, j in zip(MOTIONS, sim.argmax(1))]
    return float(np.mean(hits))


def motion_batch(frames: np.ndarray, faces: np.ndarray, device="cpu") -> tuple[dict, np.ndarray, np.ndarray, float]:
    """A motion (T, N, 3) as a VAE batch of one in the rest-pose coordinates the SGTT's latents
    use: (batch, normalised frames (T, N, 3), center, scale); x = v * scale + center maps back."""
    import torch

    from amm_lightning.animate import normalise_rest
    from amm_lightning.data.collate import LoaderSample, collate_samples
    from amm_lightning.geometry import one_ring_edges, vertex_normals_np

    _, center, scale = normalise_rest(frames[0])
    v = ((frames - center) / scale).astype(np.float32)
    sample = LoaderSample(key="gt", vertices=v, faces=faces, edges=one_ring_edges(faces, v.shape[1]),
                          normals=vertex_normals_np(v[0], faces), caption="", center=np.asarray(center, np.float32),
                          scale=float(scale), num_chunks=-(-len(v) // CHUNK))
    b = {k: (x.to(device) if torch.is_tensor(x) else x) for k, x in collate_samples([sample]).items()}
    return b, v, center, scale


def vae_reconstruction(vae, frames: np.ndarray, faces: np.ndarray, device="cpu") -> np.ndarray:
    """The VAE's reconstruction (posterior means) of a motion (T, N, 3), encoded in the
    rest-pose coordinates the SGTT's latents use, mapped back: the best any SGTT on this VAE
    can do, whatever it learns from the text."""
    import torch

    b, v, center, scale = motion_batch(frames, faces, device)
    with torch.no_grad(), torch.autocast(device_type=torch.device(device).type, enabled=False):
        out = vae(b["vertices"], b["vertex_mask"], b["edge_index"], normals=b["normals"], frame_mask=b["frame_mask"],
                  faces=b["faces"], sample_posterior=False)
    traj = out.traj_rec[0, :len(v)].float().cpu().numpy()
    traj = traj - traj[:1]  # as animate() anchors frame 0
    return (v[:1] + traj) * scale + center


def motion_metrics(frames: np.ndarray, faces: np.ndarray, rest: np.ndarray) -> dict[str, float]:
    from amm_lightning.modules.generation_metrics import generation_metrics

    out = generation_metrics(frames, faces, rest=rest)
    return {k: out[k] for k in METRIC_KEYS}


# ------------------------------------------------------------------------------ running

def run_benchmark(bundle_dir: str | Path, static_dir: Path | None = None, frames: int = 32, steps: int = 32,
                  guidance: float | None = None, seed: int = 0, out_dir: Path | None = None, meshes: list | None = None,
                  device: str = "cpu", sheets: bool = True, log=print, max_vertices: int | None = None,
                  training_captions: bool = False, latents: str | None = None, guidance_max_t: float | None = None,
                  training_shapes: bool = False, prompt_set: str = "paraphrases", rigidity: float | None = None,
                  text_calibration: bool | None = None) -> dict:
    """Every (mesh, word) generated once and measured -> the JSON-able report. ``latents``: also the text-use
    check (evaluation/text_use.py). ``guidance`` / ``guidance_max_t`` None: the bundle's. ``prompt_set``:
    a key of PROMPT_SETS. ``rigidity``: the ARAP projection of the decoded motions (amm_lightning/arap.py;
    0: none; None: the bundle's); when on, the raw decoder output's metrics are reported beside.
    ``text_calibration``: as animate's (None: the bundle's)."""
    import torch

    from amm_lightning.animate import animate, resolve_text_calibration
    from amm_lightning.bundles import load_sgtt_bundle

    bundle = load_sgtt_bundle(bundle_dir, device)
    text_calibration = resolve_text_calibration(bundle.sgtt, text_calibration)
    encoder = bundle.text_encoder(device)
    stats = bundle.latent_stats
    guidance, guidance_max_t = map(float, resolve_guidance(bundle.sampling, guidance, guidance_max_t))
    rigidity = resolve_rigidity(bundle.sampling, rigidity)
    words = list(MOTIONS)
    W = len(words)
    confusion, confusion_rot, confusion_vae, confusion_fam, confusion_fam_vae = np.zeros((5, W, W), int)
    rows, t0 = [], time.time()
    torch.manual_seed(seed)
    for mesh in held_out_meshes(static_dir, meshes, max_vertices, log, training_shapes):
        rest = mesh["vertices"]
        gts = {w: ground_truth(mesh, w, frames) for w in words}
        rel_gt = {w: relative(g, rest) for w, g in gts.items()}
        prompts = [prompt_for(w, mesh["obj"], training_captions, prompt_set) for w in words]
        raw = animate(bundle.vae.net, bundle.sgtt, encoder, rest.astype(np.float32), mesh["faces"], prompts,
                      frames, latent_stats=stats, steps=steps, guidance=guidance, guidance_max_t=guidance_max_t,
                      seed=seed, device=device, text_calibration=text_calibration).numpy().astype(np.float64)
        projected, gen = _projected(raw, rest, mesh["faces"], rigidity)
        recs = [vae_reconstruction(bundle.vae.net, gts[w], mesh["faces"], device) for w in words]
        rels = [relative(x, rest) for x in list(gen) + recs]  # generated, then the VAE's reconstructions
        fam = family_distances(mesh, np.stack(rels), words, frames)  # (2W, W)
        for i, w in enumerate(words):
            rec, rel_rec, rel = recs[i], rels[W + i], rels[i]
            confusion_vae[i, int(np.argmin([distance(rel_rec, rel_gt[v]) for v in words]))] += 1
            confusion_fam_vae[i, int(np.argmin(fam[W + i]))] += 1
            d = [distance(rel, rel_gt[v]) for v in words]
            d_rot = [aligned_distance(rel, rel_gt[v]) for v in words]
            pred, pred_rot, pred_fam = int(np.argmin(d)), int(np.argmin(d_rot)), int(np.argmin(fam[i]))
            for conf, j in ((confusion, pred), (confusion_rot, pred_rot), (confusion_fam, pred_fam)):
                conf[i, j] += 1
            (lift, turn), (gt_lift, gt_turn) = lift_and_turn(gen[i], rest), lift_and_turn(gts[w], rest)
            rows.append({"mesh": mesh["name"], "mesh_obj": mesh["obj"], "word": w, "prompt": prompts[i],
                         "pred": words[pred], "pred_family": words[pred_fam],
                         "pred_rot": words[pred_rot], "d_own": d[i], "d_nearest": min(d),
                         "generated": motion_metrics(gen[i], mesh["faces"], rest),
                         **({"generated_raw": motion_metrics(raw[i], mesh["faces"], rest)} if projected else {}),
                         "ground_truth": motion_metrics(gts[w], mesh["faces"], rest),
                         "vae_reconstruction": motion_metrics(rec, mesh["faces"], rest),
                         "continuity": boundary_continuity(rel), "continuity_gt": boundary_continuity(rel_gt[w]),
                         "continuity_vae": boundary_continuity(rel_rec), "d_vae": distance(rel_rec, rel_gt[w]),
                         "lift": lift, "turn_deg": turn, "lift_gt": gt_lift, "turn_deg_gt": gt_turn})
            if sheets and out_dir is not None:
                write_sheet(Path(out_dir) / "sheets" / f"{mesh['name']}_{w}.png", gts[w], gen[i], mesh["faces"],
                            prompts[i])
        log(f"[benchmark] {mesh['name']}: {len(rest)} vertices, {W} words "
            f"({sum(r['pred_family'] == r['word'] for r in rows if r['mesh'] == mesh['name'])}/{W} right, "
            f"{time.time() - t0:.0f}s)")
    report = {"bundle": str(bundle_dir), "words": words,
              "text_retrieval_accuracy": text_retrieval_accuracy(encoder, sorted({r["mesh_obj"] for r in rows}),
                                                                 prompt_set),
              "frames": frames, "steps": steps, "guidance": guidance, "guidance_max_t": guidance_max_t, "seed": seed,
              "training_captions": training_captions, "training_shapes": training_shapes, "prompt_set": prompt_set,
              "rigidity": rigidity, "rows": rows, "seconds": time.time() - t0,
              "text_calibration": text_calibration,
              **_accuracies(confusion, confusion_rot, confusion_vae, confusion_fam, confusion_fam_vae)}
    if latents:
        from amm_lightning.evaluation.text_use import text_use_or_skip

        report["text_use"] = text_use_or_skip(bundle, latents, device=device)
    if out_dir is not None:
        _write_report(report, Path(out_dir))
    return report


def _write_report(report: dict, out_dir: Path) -> None:
    from amm_lightning.benchmark_report import format_report

    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "benchmark.json").write_text(json.dumps(report, indent=1))
    (out_dir / "benchmark.txt").write_text(format_report(report) + "\n")


def _projected(raw: np.ndarray, rest: np.ndarray, faces: np.ndarray, rigidity: float) -> tuple[bool, np.ndarray]:
    """What animate(rigidity=...) returns (tests/generator/test_animate.py), the raw output kept beside."""
    if not rigidity:
        return False, raw
    from amm_lightning.arap import ArapProjection

    project = ArapProjection(rest, faces, rigidity)
    return True, np.stack([project(x) for x in raw]).astype(np.float64)


def _accuracies(confusion, confusion_rot, confusion_vae, confusion_fam, confusion_fam_vae) -> dict:
    def acc(c):
        return float(np.trace(c) / max(c.sum(), 1))

    return {"confusion": confusion.tolist(), "confusion_rot": confusion_rot.tolist(),
            "confusion_vae": confusion_vae.tolist(), "confusion_family": confusion_fam.tolist(),
            "accuracy_family": acc(confusion_fam), "accuracy_family_vae": acc(confusion_fam_vae),
            "accuracy_vae": acc(confusion_vae), "accuracy": acc(confusion), "accuracy_rot": acc(confusion_rot),
            "chance": 1.0 / len(confusion)}


def write_sheet(path: Path, gt: np.ndarray, gen: np.ndarray, faces: np.ndarray, prompt: str, size: int = 112) -> None:
    """8 evenly spaced frames, ground truth | generated side by side, one shared camera."""
    from amm_lightning.render.preview import label_image, render_comparison, write_png

    pick = np.unique(np.linspace(0, len(gen) - 1, 8).round().astype(int))
    frames = render_comparison([("ground truth", gt[pick]), (f"generated: {prompt[:28]}", gen[pick])], faces,
                               size=size)
    frames = [label_image(f, f"t={t}", bottom=True) for f, t in zip(frames, pick)]  # the real frame index
    rows = [np.concatenate(frames[i:i + 4], axis=1) for i in range(0, len(frames), 4)]
    rows[-1] = np.pad(rows[-1], ((0, 0), (0, rows[0].shape[1] - rows[-1].shape[1]), (0, 0)), constant_values=255)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_png(path, np.concatenate(rows, axis=0))


# ------------------------------------------------------------------------------- report

def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m amm_lightning.benchmark", description=__doc__.split("\n\n")[0])
    p.add_argument("--bundle", required=True, help="SGTT bundle folder")
    p.add_argument("--static-dir", default=None,
                   help="folder with alien.glb / dragon.glb (default ../shared/data/real/static when present)")
    p.add_argument("--no-static", action="store_true", help="procedural held-out shapes only")
    p.add_argument("--meshes", nargs="+", default=None, help="only these held-out meshes (names as printed)")
    p.add_argument("--max-vertices", type=int, default=None,
                   help="skip held-out meshes with more vertices (the demo: 4096, its subset's bound)")
    p.add_argument("--frames", type=int, default=32)
    p.add_argument("--steps", type=int, default=32)
    p.add_argument("--guidance", type=float, default=None, help="CFG scale (default: the bundle's)")
    p.add_argument("--guidance-max-t", type=float, default=None,
                   help="guidance only for t <= this (1: every step, the paper; default: the bundle's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="cpu")
    p.add_argument("--out", default=None,
                   help="folder for benchmark.json / .txt and sheets/ (default: <bundle>/benchmark)")
    p.add_argument("--no-sheets", action="store_true")
    p.add_argument("--latents", default=None, metavar="DIR",
                   help="a latent subset the SGTT did not train on (e.g. data/latents/demo/DM_4096v_16f_val): "
                        "also print its flow loss with the own caption / another word's / the null condition")
    p.add_argument("--prompt-set", choices=sorted(PROMPT_SETS), default="paraphrases",
                   help="which held-out paraphrases: the benchmark's, or a second set to check a change on")
    p.add_argument("--training-captions", action="store_true",
                   help="diagnostic: prompt with the training caption templates instead of the held-out paraphrases")
    p.add_argument("--training-shapes", action="store_true",
                   help="diagnostic: the procedural shapes at resolutions the clip generator draws (no static meshes)")
    p.add_argument("--rigidity", type=float, default=None,
                   help="ARAP projection of each decoded motion (amm_lightning/arap.py; 0: none, the decoder's "
                        "output; default: the bundle's, as amm-sample); when on, the raw output's metrics are printed too")
    p.add_argument("--no-text-calibration", action="store_true",
                   help="sample without the bundle's text calibration (models/text_readout.py), to compare")
    args = p.parse_args(argv)
    from amm_lightning.bundles import BundleError

    try:
        if args.frames < 1 or args.steps < 1:
            raise BenchmarkError(f"--frames and --steps must be >= 1, got {args.frames}, {args.steps}")
        if args.guidance_max_t is not None and not 0.0 <= args.guidance_max_t <= 1.0:
            raise BenchmarkError(f"--guidance-max-t must be in [0, 1] (t = 1: noise), got {args.guidance_max_t}")
        if args.rigidity is not None and (not np.isfinite(args.rigidity) or args.rigidity < 0):
            raise BenchmarkError(f"--rigidity must be a finite number >= 0, got {args.rigidity}")
        static = None
        if not args.no_static:
            static = Path(args.static_dir or "../shared/data/real/static")
            if args.static_dir and not static.is_dir():
                raise BenchmarkError(f"--static-dir {static}: folder not found")
            static = static if static.is_dir() else None
        out = Path(args.out) if args.out else Path(args.bundle) / "benchmark"
        report = run_benchmark(args.bundle, static, args.frames, args.steps, args.guidance, args.seed, out,
                               args.meshes, args.device, sheets=not args.no_sheets,
                               log=lambda s: print(s, file=sys.stderr), max_vertices=args.max_vertices,
                               training_captions=args.training_captions, latents=args.latents,
                               guidance_max_t=args.guidance_max_t, training_shapes=args.training_shapes,
                               prompt_set=args.prompt_set, rigidity=args.rigidity,
                               text_calibration=False if args.no_text_calibration else None)
    except (BenchmarkError, BundleError, SampleError, FileNotFoundError) as e:
        print(f"benchmark: error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    from amm_lightning.benchmark_report import format_report

    print(format_report(report))
    print(f"(sheets and JSON: {out})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
