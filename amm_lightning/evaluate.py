"""Evaluate an exported VAE bundle on a shard split, or generated animations (paper Sec.
"Evaluation Metrics").

    python -m amm_lightning.evaluate --bundle exports/vae_tiny --shards data/demo/DM_4096v_16f_test \
        [--frames 16] [--batch-size 4] [--max-batches N] [--write-glb OUT --num-glb 4] [--preview]
        [--json out.json]
    python -m amm_lightning.evaluate --generated out/samples/ [more.npz ...] [--json out.json]

Reads the split through the datamodule's deterministic test stream, reconstructs each
batch with the posterior mean (sample_posterior=False) and reports AVE, rho_abn (2/5/10),
AMD (reconstruction and ground truth) and static_ave (the AVE of predicting frame 0 for
every frame: a model that learned motion beats it) from amm_lightning.modules.metrics, averaged
over samples (every clip weighs the same, as in validation). Metrics are in shard
(unit-cube) units; GLBs are written in original coordinates (v * scale + center).
``--preview [DIR]`` renders the same samples as ground truth | reconstruction side by side
(amm_lightning/render: <key>_preview.gif and <key>_preview_sheet.png, a PNG contact sheet),
into DIR or else the --write-glb folder.

``--generated`` scores generated animations instead (amm_lightning/evaluate_generated.py): the .npz files amm-sample writes
(vertices (T, N, 3), faces (M, 3); the rest pose is the array ``rest`` (N, 3) when the file
has one, else frame 0), or folders of them. It reports the generation metrics of
modules/generation_metrics.py (AMD, rho_abn^2 against the rest pose, LRE, SIR), averaged over
files, next to the paper's values (Table 1, AnimateAnyMesh++). ``--json -`` prints the JSON
document on stdout (the table then goes to stderr).

Exit status: 0 ok, 1 no sample evaluated, 2 usage errors / missing or refused bundle
(amm_lightning.bundles: one-line reason, --debug for the traceback) / missing shards / a
generated file that is missing, not an npz, or holds wrong shapes or non-finite values.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

from amm_lightning.evaluation import (DEFAULT_FRAMES, build_test_loader, evaluate, format_table, shard_source,
                                      usage_error, write_json)
from amm_lightning.modules.metrics import metric_names


def build_parser() -> argparse.ArgumentParser:
    from data_prep.helpfmt import DefaultsHelpFormatter

    p = argparse.ArgumentParser(prog="amm-eval", description=__doc__.split("\n\n")[0], formatter_class=DefaultsHelpFormatter)
    p.add_argument("--bundle", default=None, help="exported VAE bundle folder (amm-export)")
    p.add_argument("--shards", default=None,
                   help="subset folder (data/demo/DM_4096v_16f_test), subset name with "
                        "--data-dir, glob / brace pattern of .tar shards, or URL")
    p.add_argument("--generated", nargs="+", default=None, metavar="NPZ_OR_DIR",
                   help="score generated animations (amm-sample --format npz files, or folders "
                        "of them) with the generation metrics instead of a bundle on shards")
    p.add_argument("--sir-frames", type=int, default=None,
                   help="frames evaluated for SIR per animation (None: 8, evenly spaced)")
    p.add_argument("--data-dir", default=None, help="shard root for a subset name in --shards")
    p.add_argument("--frames", type=int, default=None,
                   help="frames per sequence (None: the subset's T, else 64); longer "
                        "sequences are cut to their first FRAMES frames")
    p.add_argument("--batch-size", type=int, default=4, help="samples per batch")
    p.add_argument("--max-batches", type=int, default=None, help="stop after N batches")
    p.add_argument("--num-workers", type=int, default=0, help="loader worker processes")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu", help="cpu, cuda, cuda:1, ...")
    p.add_argument("--write-glb", default=None, metavar="OUTDIR",
                   help="write <key>_gt.glb and <key>_rec.glb of the first samples here")
    p.add_argument("--num-glb", type=int, default=4, help="how many samples get GLBs / previews")
    p.add_argument("--preview", nargs="?", const="", default=None, metavar="OUTDIR",
                   help="render <key>_preview.gif (ground truth | reconstruction; with "
                        "--generated: rest pose | generated) + a PNG contact sheet of the first "
                        "--num-glb samples into OUTDIR (none given: the --write-glb folder)")
    p.add_argument("--preview-size", type=int, default=192, help="pixels per preview panel")
    p.add_argument("--fps", type=float, default=30.0, help="frame rate of the written GLBs")
    p.add_argument("--json", default=None, metavar="PATH",
                   help="write the results here ('-': print the JSON on stdout)")
    p.add_argument("--per-sample", action="store_true", help="also print one line per sample")
    p.add_argument("--debug", action="store_true", help="show tracebacks of refused bundles")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.batch_size < 1 or (args.frames is not None and args.frames < 1) or args.num_glb < 0:
        return usage_error("--batch-size and --frames must be >= 1, --num-glb >= 0")
    if args.preview_size < 16:
        return usage_error("--preview-size must be >= 16")
    if args.generated is not None:
        if args.bundle or args.shards:
            return usage_error("--generated scores files on their own; leave out --bundle/--shards")
        from amm_lightning.evaluate_generated import run_generated

        return run_generated(args)
    if not args.bundle or not args.shards:
        return usage_error("give --bundle and --shards (a reconstruction evaluation) or "
                            "--generated FILES (generation metrics)")
    preview_dir = (args.preview or args.write_glb) if args.preview is not None else None
    if args.preview is not None and not preview_dir:
        return usage_error("--preview needs a folder: --preview OUTDIR (or --write-glb OUTDIR)")
    bundle = Path(args.bundle)
    from amm_lightning.bundles import cli_errors, load_bundle

    try:
        with cli_errors("amm-eval", args.debug):  # refused bundle: one line, exit 2
            loaded = load_bundle(bundle)
    except SystemExit as e:
        return int(e.code)
    net, meta = loaded.net, loaded.config
    spec, data_dir, subset_frames = shard_source(args.shards, args.data_dir)
    frames = args.frames or subset_frames or DEFAULT_FRAMES
    try:
        loader = build_test_loader(spec, data_dir, frames, args.batch_size, args.num_workers)
    except FileNotFoundError as e:
        return usage_error(f"shards not found: {args.shards} ({e})")

    t0 = time.perf_counter()
    result = evaluate(net, loader, args.device, args.max_batches, args.write_glb, args.num_glb,
                      args.fps, preview_dir=preview_dir, preview_size=args.preview_size)
    result = {"bundle": str(bundle), "shards": args.shards, "frames": frames,
              "batch_size": args.batch_size, "device": str(args.device),
              "global_step": meta.get("global_step"), "seconds": round(time.perf_counter() - t0, 3),
              **result}
    out = sys.stderr if args.json == "-" else sys.stdout
    if args.per_sample:
        for row in result["samples"]:
            print(" ".join([row["key"]] + [f"{k}={row[k]:.5g}" for k in metric_names()]), file=out)
    print(format_table(result), file=out)
    if result["glb"]:
        print(f"{len(result['glb'])} GLB files in {args.write_glb}", file=out)
    if result["previews"]:
        print(f"{len(result['previews'])} preview files in {preview_dir}", file=out)
    write_json(args.json, result)
    if result["num_samples"] == 0:
        print(f"amm-eval: no sample evaluated from {args.shards}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
