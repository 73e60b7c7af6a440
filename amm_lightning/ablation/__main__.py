"""python -m amm_lightning.ablation {tables,sweep,report} (see amm_lightning/ablation/__init__.py)."""

from __future__ import annotations

import argparse
import shlex
import sys

from .report import ReportError, write_report
from .sweep import run_sweep, sweep_command
from .tables import TABLES, write_configs

PROG = "amm-ablation"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m amm_lightning.ablation",
                                description="Sweep and report the paper's DyMeshVAE-Flex ablation tables.")
    sub = p.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("tables", help="list the tables, their rows and configs")
    t.add_argument("--write-configs", action="store_true",
                   help="(re)generate conf/model/ablation/*.yaml from amm_lightning/ablation/tables.py")
    s = sub.add_parser("sweep", help="run (or print) a table's Hydra multirun, one job per row",
                       epilog="Anything after the options is passed to the train entry, e.g. "
                              "trainer.max_steps=150 or hydra/launcher=submitit_slurm.")
    s.add_argument("table", choices=sorted(TABLES))
    s.add_argument("--tiny", action="store_true", help="experiment=ablation/tiny (demo shards, CPU) "
                   "instead of ablation/curriculum (the paper's schedule)")
    s.add_argument("--rows", default=None, help="comma-separated row names (default: every row)")
    s.add_argument("--print", dest="print_only", action="store_true", help="print the command, do not run it")
    r = sub.add_parser("report", help="the runs' test metrics beside the paper's, as Markdown + CSV")
    r.add_argument("runs_dir")
    r.add_argument("--table", required=True, choices=sorted(TABLES))
    r.add_argument("--out", default="table.md", help="Markdown file (default table.md)")
    r.add_argument("--csv", default=None, help="CSV file (default: --out with .csv)")
    return p


def main(argv: list[str] | None = None) -> int:
    args, extra = build_parser().parse_known_args(argv)
    if args.cmd == "tables" and args.write_configs:
        for path in write_configs():
            print(f"[amm_lightning] wrote {path}")
        return 0
    if args.cmd == "tables":
        for t in TABLES.values():
            print(f"{t.name}  ({t.paper_label}) {t.title}")
            for row in t.rows:
                print(f"  {row.name:<12} {row.label:<22} model={row.option}")
        return 0
    if args.cmd == "sweep":
        rows = [x for x in args.rows.split(",") if x] if args.rows else None
        try:
            cmd = sweep_command(args.table, rows, tiny=args.tiny, overrides=extra)
        except KeyError as e:
            print(f"{PROG}: error: {e.args[0]}", file=sys.stderr)
            return 2
        if args.print_only:
            print(shlex.join(cmd))
            return 0
        return run_sweep(cmd)
    if extra:
        print(f"{PROG}: error: unrecognised arguments: {' '.join(extra)}", file=sys.stderr)
        return 2
    try:
        md, csv_path = write_report(args.runs_dir, args.table, args.out, args.csv)
    except ReportError as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 2
    print(md.read_text(), end="")
    print(f"[amm_lightning] wrote {md} and {csv_path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
