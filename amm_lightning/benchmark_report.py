"""The benchmark's printed report (``python -m amm_lightning.benchmark``): accuracy, the confusion
matrix, the motion metrics beside the ground truth, the VAE's reconstruction, the static row and the
paper's values where ours is computed the same way, the chunk continuity and the alien's lift / turn."""

from __future__ import annotations

import numpy as np

from amm_lightning.benchmark import AMP, FAMILY_AMPS, FAMILY_FREQS, FAMILY_PHASES, FREQ, METRIC_KEYS, STATIC_MESHES


def _mean(rows: list[dict], key: str, sub: str | None = None) -> float:
    vals = [r[key][sub] if sub else r[key] for r in rows]
    vals = [v for v in vals if v == v]  # drop NaN (no chunk boundary)
    return float(np.mean(vals)) if vals else float("nan")


def words_line(report: dict) -> str:
    """How many words are right on more than half of their meshes (issue 18's target reads it), each word's count."""
    conf = report["confusion_family"]
    right = {w: int(conf[i][i]) for i, w in enumerate(report["words"])}
    meshes = [sum(row) for row in conf]
    held = sum(r > m / 2 for r, m in zip(right.values(), meshes))
    return (f"words right on more than half of their {max(meshes)} meshes: {held} of {len(right)} ("
            + ", ".join(f"{w} {c}" for w, c in right.items()) + ")")


def format_report(report: dict) -> str:
    from amm_lightning.modules.generation_metrics import PAPER_REFERENCE

    words, rows = report["words"], report["rows"]
    W = len(words)
    n = sum(map(sum, report["confusion"]))
    which = ("TRAINING captions (diagnostic, not held out)" if report.get("training_captions") else
             "paraphrased prompts" + ("" if report.get("prompt_set", "paraphrases") == "paraphrases"
                                      else f" (set {report['prompt_set']})"))
    where = "TRAINING shapes (diagnostic)" if report.get("training_shapes") else "held-out meshes"
    lines = [f"text alignment on {len({r['mesh'] for r in rows})} {where} x {W} words, {which}, "
             f"{report['frames']} frames, {report['steps']} steps, CFG {report['guidance']}"
             f" (t <= {report.get('guidance_max_t', 1.0):g})"
             + (f", ARAP rigidity {report['rigidity']:g}" if report.get("rigidity") else "")
             + (", text calibrated" if report.get("text_calibration") else ""),
             f"accuracy {report['accuracy_family']:.3f} ({int(round(report['accuracy_family'] * n))}/{n}; chance "
             f"{report['chance']:.3f}): nearest word's motion family ({len(FAMILY_AMPS)} amplitudes x "
             f"{len(FAMILY_FREQS)} frequencies x {len(FAMILY_PHASES)} starting phases); VAE reconstruction of the "
             f"ground truth (the ceiling) {report['accuracy_family_vae']:.3f}",
             f"  one instance per word (amplitude {AMP}, frequency {FREQ}, phase 0): {report['accuracy']:.3f}, up to "
             f"a global rotation {report['accuracy_rot']:.3f}, VAE ceiling {report['accuracy_vae']:.3f}; prompt's "
             f"nearest training caption of the same word {report['text_retrieval_accuracy']:.3f}",
             "confusion (rows: prompted word, columns: nearest motion family):",
             " " * 7 + "".join(f"{w[:5]:>6}" for w in words)]
    for i, w in enumerate(words):
        lines.append(f"{w:<7}" + "".join(f"{c:>6}" for c in report["confusion_family"][i]))
    lines.append(words_line(report))
    lines.append(f"{'metric':<13}{'generated':>10}{'ground truth':>13}{'VAE rec.':>10}{'static':>7}{'paper':>9}")
    for key in METRIC_KEYS:
        # paper values only where ours is computed the same way (sir_faces is ours only)
        ref = PAPER_REFERENCE.get(key) if key != "sir_faces" else None
        lines.append(f"{key:<13}{_mean(rows, 'generated', key):>10.4g}{_mean(rows, 'ground_truth', key):>13.4g}"
                     f"{_mean(rows, 'vae_reconstruction', key):>10.4g}{0.0:>7.3g}"
                     + (f"{ref:>9.4g}" if ref is not None else f"{'-':>9}"))
    if any("generated_raw" in r for r in rows):
        lines.append(f"  (generated: ARAP-projected, rigidity {report['rigidity']:g}; the decoder's own output: "
                     + ", ".join(f"{k} {_mean(rows, 'generated_raw', k):.4g}" for k in METRIC_KEYS) + ")")
    for name, sub, what in (("chunk return", "return", "disp. at t=16,32.. / mean"),
                            ("chunk step", "step", "step into t=16,32.. / mean")):
        lines.append(f"{name:<13}{_mean(rows, 'continuity', sub):>10.3f}{_mean(rows, 'continuity_gt', sub):>13.3f}"
                     f"{_mean(rows, 'continuity_vae', sub):>10.3f}{'-':>7}{'-':>9}   ({what})")
    lines.append(f"{'distance':<13}{_mean(rows, 'd_own'):>10.4f}{0.0:>13.3g}{_mean(rows, 'd_vae'):>10.4f}"
                 f"{'-':>7}{'-':>9}   (to the prompted word's ground truth)")
    for mesh in sorted({r["mesh"] for r in rows} & set(STATIC_MESHES)):
        for w in ("jump", "spin"):
            r = next((r for r in rows if r["mesh"] == mesh and r["word"] == w), None)
            if r:
                lines.append(f"{mesh} '{r['prompt']}': centre lift {r['lift']:.1%} of height (gt {r['lift_gt']:.1%}), "
                             f"turn {r['turn_deg']:.0f} deg (gt {r['turn_deg_gt']:.0f})")
    if report.get("text_use"):
        from amm_lightning.evaluation.text_use import format_text_use

        lines.append(format_text_use(report["text_use"]))
    return "\n".join(lines)
