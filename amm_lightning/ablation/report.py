"""Collect the test metrics of an ablation sweep's runs into the paper's table layout.

    python -m amm_lightning.ablation report RUNS_DIR --table hybrid --out table.md [--csv table.csv]

A run is a folder with ``config_resolved.yaml`` (written by the train entry) anywhere under
RUNS_DIR. Its row is ``ablation.row`` of that config (the model option names it), its test
set the datamodule's test split, and its numbers:
  * ``test/<metric>`` of its metrics.csv (the CSV logger's, ``<run>/csv/metrics.csv``): the
    trainer's test pass after fit (``test: true`` in the ablation experiments);
  * ``<run>/eval/*.json`` written by ``amm-eval --json`` (e.g. on DM_50000v_64f_test), one
    more test set each (named by the JSON's ``shards``).
Every table row is listed in the paper's order with the paper's numbers beside ours; a row
without a run is shown as "missing", never dropped. Rows sharing a config (M1 = Flex only)
share a run. Several runs of one row: the newest run tagged with this table wins, else the
newest of any table.
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

from omegaconf import OmegaConf

from .tables import METRIC_TITLES, METRICS, Table, get_table

REPORTED: tuple[str, ...] = (*METRICS, "static_ave")  # ours; static_ave = rest-pose baseline
MISSING = "missing"


class ReportError(ValueError):
    """A runs folder that cannot be read; one line naming the path."""


@dataclass
class RunResult:
    path: Path
    row: str  # model option name (conf/model/ablation/<row>.yaml)
    table: str | None  # ablation.table of the sweep that ran it
    test_set: str | None  # the trainer's test split
    metrics: dict[str, dict[str, float]] = field(default_factory=dict)  # test set -> metric -> value
    mtime: float = 0.0


def _spec_name(spec) -> str | None:
    """'DM_4096v_16f_test' from a subset name, a folder path or a glob inside one."""
    if spec is None:
        return None
    if isinstance(spec, (list, tuple)):
        return "+".join(filter(None, (_spec_name(s) for s in spec))) or None
    p = Path(str(spec).rstrip("/"))
    while p.name and any(c in p.name for c in "*?[{") or p.suffix == ".tar":
        p = p.parent
    return p.name or str(spec)


def _test_set(cfg) -> str | None:
    data = cfg.get("data") or {}
    if data.get("test") is not None:
        return _spec_name(data.get("test"))
    stages = data.get("stages") or []
    return _spec_name(stages[-1].get("test")) if stages else None


def read_csv_test_metrics(path: Path) -> dict[str, float]:
    """The last logged value of every ``test/<name>`` column of a Lightning metrics.csv."""
    found: dict[str, float] = {}
    with open(path, newline="") as f:
        for rec in csv.DictReader(f):
            for key, value in rec.items():
                if key and key.startswith("test/") and value not in (None, ""):
                    try:
                        found[key[len("test/"):]] = float(value)
                    except ValueError:
                        raise ReportError(f"{path}: column {key!r} holds {value!r}, not a number") from None
    return found


def read_eval_json(path: Path) -> tuple[str, dict[str, float]]:
    try:
        result = json.loads(path.read_text())
        metrics = {k: float(v) for k, v in result["metrics"].items()}
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as e:
        raise ReportError(f"{path}: not an amm-eval result ({type(e).__name__}: {e})") from None
    return _spec_name(result.get("shards")) or path.stem, metrics


def read_run(run_dir: Path) -> RunResult | None:
    """One run folder -> its result (None when it is no ablation run: no ablation.row)."""
    cfg_path = run_dir / "config_resolved.yaml"
    try:
        cfg = OmegaConf.load(cfg_path)
    except Exception as e:
        raise ReportError(f"{cfg_path}: unreadable config ({type(e).__name__}: {' '.join(str(e).split())})") from None
    ablation = cfg.get("ablation") or {}
    row = ablation.get("row")
    if not row:
        return None
    res = RunResult(run_dir, str(row), ablation.get("table"), _test_set(cfg), mtime=cfg_path.stat().st_mtime)
    csvs = sorted(run_dir.glob("csv/metrics.csv")) or sorted(run_dir.glob("*/metrics.csv"))
    for path in csvs:
        found = read_csv_test_metrics(path)
        if found:
            res.metrics[res.test_set or "test"] = found
            res.mtime = max(res.mtime, path.stat().st_mtime)
    for path in sorted(run_dir.glob("eval/*.json")):
        name, found = read_eval_json(path)
        res.metrics[name] = found
    return res


def find_runs(root: Path) -> list[RunResult]:
    root = Path(root)
    if not root.is_dir():
        raise ReportError(f"{root}: runs folder not found")
    runs = [read_run(p.parent) for p in sorted(root.rglob("config_resolved.yaml"))]
    return [r for r in runs if r is not None]


def pick_runs(table: Table, runs: list[RunResult]) -> dict[str, RunResult]:
    """model option -> the run that stands for it in this table."""
    chosen: dict[str, RunResult] = {}
    for model in table.models():
        cands = [r for r in runs if r.row == model]
        if cands:
            chosen[model] = max(cands, key=lambda r: (r.table == table.name, bool(r.metrics), r.mtime))
    return chosen


def _fmt(v: float | None) -> str:
    if v is None:
        return MISSING
    if not math.isfinite(v):
        return str(v)
    return f"{v:.4f}" if v == 0 or abs(v) >= 5e-5 else f"{v:.2e}"


@dataclass
class Block:
    """One test set's part of the table: ours on ``test_set``, the paper's on ``paper_set``."""

    test_set: str
    paper_set: str


def blocks(table: Table, chosen: dict[str, RunResult]) -> list[Block]:
    ours: list[str] = []
    for run in chosen.values():
        for name in run.metrics:
            if name not in ours:
                ours.append(name)
    if not ours:
        ours = [table.test_sets[0]]
    # paper sets first in the paper's order, then any other set of ours beside the main paper set
    ordered = [s for s in table.test_sets if s in ours] + [s for s in ours if s not in table.test_sets]
    return [Block(s, s if s in table.test_sets else table.test_sets[0]) for s in ordered]


def build_rows(table: Table, runs: list[RunResult]) -> tuple[list[dict], list[Block]]:
    """One dict per (test-set block, table row): ours, the paper's and where ours came from."""
    chosen = pick_runs(table, runs)
    out = []
    blks = blocks(table, chosen)
    for blk in blks:
        for row in table.rows:
            run = chosen.get(row.model)
            mine = (run.metrics.get(blk.test_set) if run is not None else None) or {}
            paper = row.paper_metrics(blk.paper_set) or {}
            rec = {"table": table.name, "row": row.name, "label": row.label, "config": row.option,
                   "test_set": blk.test_set, "paper_test_set": blk.paper_set,
                   "run": str(run.path) if run is not None else "",
                   "status": "ok" if mine else MISSING}
            for m in REPORTED:
                rec[m] = mine.get(m)
            for m in METRICS:
                rec[f"paper_{m}"] = paper.get(m)
            out.append(rec)
    return out, blks


def to_markdown(table: Table, records: list[dict], blks: list[Block], runs_dir: Path) -> str:
    lines = [f"## Tab. {table.paper_label.removeprefix('tab:')}: {table.title}", "",
             f"Runs: `{runs_dir}` (amm_lightning.ablation table `{table.name}`). Ours: the runs' test "
             "metrics; paper: the paper's numbers for its test set. static AVE: the rest-pose "
             "baseline (frame 0 predicted for every frame) on our test set."]
    if table.note:
        lines += ["", table.note]
    head = ["Experiment", "config"]
    for m in METRICS:
        head += [METRIC_TITLES[m], f"{METRIC_TITLES[m]} (paper)"]
    head += [METRIC_TITLES["static_ave"], "run"]
    for blk in blks:
        lines += ["", f"### ours: {blk.test_set} | paper: {blk.paper_set}", "",
                  "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        recs = [r for r in records if r["test_set"] == blk.test_set]
        for rec in recs:
            cells = [rec["label"], f"`{rec['config']}`"]
            for m in METRICS:
                cells += [_fmt(rec[m]), _fmt(rec[f"paper_{m}"])]
            run = Path(rec["run"]).name if rec["run"] else MISSING
            cells += [_fmt(rec["static_ave"]), run]
            lines.append("| " + " | ".join(cells) + " |")
        missing = [r["row"] for r in recs if r["status"] == MISSING]
        if missing:
            lines += ["", f"Missing on {blk.test_set} (no run with test metrics): {', '.join(missing)}."]
    unmatched = [s for s in table.test_sets if s not in {b.test_set for b in blks}]
    for s in unmatched:
        lines += ["", f"Paper test set {s}: no run was evaluated on it (amm-eval --bundle RUN/export/... "
                      f"--shards {s} --json RUN/eval/{s}.json adds it)."]
    return "\n".join(lines) + "\n"


def to_csv(records: list[dict]) -> str:
    buf = io.StringIO()
    if records:
        w = csv.DictWriter(buf, fieldnames=list(records[0]), lineterminator="\n")
        w.writeheader()
        for rec in records:
            w.writerow({k: ("" if v is None else v) for k, v in rec.items()})
    return buf.getvalue()


def write_report(runs_dir: Path, table_name: str, out_md: Path, out_csv: Path | None = None) -> tuple[Path, Path]:
    table = get_table(table_name)
    runs = find_runs(Path(runs_dir))
    records, blks = build_rows(table, runs)
    out_md = Path(out_md)
    out_csv = Path(out_csv) if out_csv is not None else out_md.with_suffix(".csv")
    for path in (out_md, out_csv):
        path.parent.mkdir(parents=True, exist_ok=True)
    out_md.write_text(to_markdown(table, records, blks, Path(runs_dir)))
    out_csv.write_text(to_csv(records))
    return out_md, out_csv
