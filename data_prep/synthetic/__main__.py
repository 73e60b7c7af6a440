"""`python -m data_prep.synthetic --out DIR --clips K --seed S`: shards of K procedural
clips through the standard pipeline (optionally also the raw clips as .npz)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from data_prep.cli import BarReport, LineReport, print_summary
from data_prep.pipeline import prepare
from data_prep.synthetic import make_clip, synthetic_sources


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m data_prep.synthetic", description=__doc__.split("\n")[0])
    p.add_argument("--out", required=True)
    p.add_argument("--clips", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("-j", "--jobs", type=int, default=1)
    p.add_argument("--reverse", action="store_true")
    p.add_argument("--float16", action="store_true")
    p.add_argument("--npz", default=None, help="also write each raw clip as DIR/<name>.npz")
    p.add_argument("-q", "--quiet", action="store_true")
    args = p.parse_args(argv)
    if args.npz:
        for i in range(args.clips):
            m = make_clip(args.seed, i)
            path = Path(args.npz) / f"{m.source.replace('/', '_')}.npz"
            path.parent.mkdir(parents=True, exist_ok=True)
            np.savez(path, vertices=m.vertices, faces=m.faces, fps=m.fps, caption=m.caption,
                     clip=m.clip, licence=m.licence)
    report = None if args.quiet else BarReport() if sys.stdout.isatty() else LineReport()
    try:
        summary = prepare([], args.out, sources=synthetic_sources(args.clips, args.seed),
                          jobs=args.jobs, reverse=args.reverse, on_progress=report,
                          vertex_dtype="float16" if args.float16 else "float32")
    finally:
        if report is not None:
            report.close()
    if not args.quiet:
        print_summary(summary)
    else:
        print(json.dumps({k: summary[k] for k in ("accepted_sources", "rejected_sources",
                                                  "windows", "samples_written")}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
