"""The report command on hand-made run folders (the files the train entry and amm-eval
write), and the monitored metric the train entry hands to a sweeper."""

from __future__ import annotations

import csv
import json
import os
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from amm_lightning import train as train_mod
from amm_lightning.ablation.__main__ import main as ablation_main
from amm_lightning.ablation.report import ReportError, find_runs, write_report
from amm_lightning.ablation.tables import get_table


def make_run(root: Path, folder: str, row: str, table: str | None, test: dict | None,
             test_set: str = "DM_4096v_16f_test", evals: dict | None = None, mtime: float | None = None) -> Path:
    """A run folder as train writes it: config_resolved.yaml + csv/metrics.csv (+ eval JSONs)."""
    run = root / folder
    (run / "csv").mkdir(parents=True)
    OmegaConf.save(OmegaConf.create({"ablation": {"row": row, "table": table}, "data": {
        "test": None, "stages": [{"name": "16f", "test": test_set}]}}), run / "config_resolved.yaml")
    with open(run / "csv" / "metrics.csv", "w", newline="") as f:
        cols = ["step", "train/loss", "val/ave"] + [f"test/{k}" for k in (test or {})]
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        w.writerow({"step": 9, "train/loss": 0.5, "val/ave": 0.2})  # a training row: no test values
        if test:
            w.writerow({"step": 10, **{f"test/{k}": v for k, v in test.items()}})
    for name, metrics in (evals or {}).items():
        (run / "eval").mkdir(exist_ok=True)
        (run / "eval" / f"{name}.json").write_text(json.dumps({"shards": f"/data/{name}", "metrics": metrics}))
    if mtime is not None:
        for p in run.rglob("*"):
            os.utime(p, (mtime, mtime))
    return run


def metrics(ave: float, rho2: float) -> dict:
    return {"ave": ave, "static_ave": 0.05, "rho_abn_2": rho2, "rho_abn_5": rho2 / 4, "rho_abn_10": rho2 / 8,
            "amd_rec": 0.01}


def read_csv(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_report_rows_in_paper_order_with_missing_rows_and_eval_sets(tmp_path):
    runs = tmp_path / "runs"
    make_run(runs, "0_baseline", "baseline", "hybrid", metrics(0.031, 0.0123),
             evals={"DM_50000v_64f_test": metrics(0.041, 0.0321)})
    make_run(runs, "1_flex_only", "flex_only", "hybrid", metrics(0.021, 0.0111))
    make_run(runs, "2_full", "full", "hybrid", None)  # a run that never reached its test pass
    md, csv_path = write_report(runs, "hybrid", tmp_path / "out" / "table.md")
    assert csv_path == tmp_path / "out" / "table.csv"
    recs = read_csv(csv_path)
    table = get_table("hybrid")
    # two blocks (our own test split beside the paper's main set, and the 50K eval JSON beside
    # the paper's 50K numbers), each with every row in the paper's order
    assert [r["row"] for r in recs] == [r.name for r in table.rows] * 2
    own = {r["row"]: r for r in recs if r["test_set"] == "DM_4096v_16f_test"}
    big = {r["row"]: r for r in recs if r["test_set"] == "DM_50000v_64f_test"}
    assert {r["paper_test_set"] for r in own.values()} == {"DM_8192v_64f_test"}
    assert float(own["baseline"]["ave"]) == 0.031 and float(own["baseline"]["paper_ave"]) == 0.0126
    assert float(big["baseline"]["rho_abn_2"]) == 0.0321 and float(big["baseline"]["paper_rho_abn_2"]) == 0.0175
    # M1 is the Flex-only config: the same run stands for both rows
    assert own["m1"]["run"] == own["flex_only"]["run"] and float(own["m1"]["ave"]) == 0.021
    for name in ("plta_only", "m2", "full"):  # no run / no test metrics: shown, marked missing
        assert own[name]["status"] == "missing" and own[name]["ave"] == ""
        assert float(own[name]["paper_ave"]) > 0  # the paper's numbers are still there
    text = md.read_text()
    assert text.count("| Ours (Full) |") == 2 and "| w/ (b) PLTA only | `ablation/plta_only` | missing | 0.0102 |" in text
    assert "| Baseline | `ablation/baseline` | 0.0310 | 0.0126 | 0.0123 | 0.0080 |" in text
    assert "static AVE" in text and "0.0500" in text
    assert ("Missing on DM_4096v_16f_test (no run with test metrics): plta_only, vnor_only, flex_tdgw, m2, m3, "
            "full." in text)
    assert "Missing on DM_50000v_64f_test (no run with test metrics): flex_only, plta_only," in text
    assert "DM_8192v_64f_test: no run was evaluated on it" in text


def test_report_prefers_this_tables_newest_run(tmp_path):
    runs = tmp_path / "runs"
    make_run(runs, "a/0_baseline", "baseline", "plta", metrics(0.5, 0.5), mtime=1_000)
    make_run(runs, "b/0_baseline", "baseline", "plta", metrics(0.4, 0.4), mtime=2_000)
    make_run(runs, "c/0_baseline", "baseline", "hybrid", metrics(0.3, 0.3), mtime=3_000)  # other table
    make_run(runs, "d/0_flex_only", "flex_only", "hybrid", metrics(0.2, 0.2))
    make_run(runs, "e", "flex_tdgw", "tdgw", None)
    (runs / "not_ablation").mkdir()
    OmegaConf.save(OmegaConf.create({"task_name": "vae_tiny"}), runs / "not_ablation" / "config_resolved.yaml")
    assert len(find_runs(runs)) == 5  # folders without ablation.row are no ablation runs
    _, csv_path = write_report(runs, "plta", tmp_path / "plta.md")
    recs = {r["row"]: r for r in read_csv(csv_path)}
    assert recs["lhop1"]["run"].endswith("b/0_baseline") and float(recs["lhop1"]["ave"]) == 0.4
    # a row's config run by another table's sweep still fills it
    _, csv_path = write_report(runs, "tdgw", tmp_path / "tdgw.md", tmp_path / "x" / "tdgw.csv")
    recs = {r["row"]: r for r in read_csv(csv_path)}
    assert float(recs["without"]["ave"]) == 0.2 and recs["with"]["status"] == "missing"


def test_report_cli_and_bad_inputs(tmp_path, capsys):
    assert ablation_main(["report", str(tmp_path / "nothing"), "--table", "tdgw",
                          "--out", str(tmp_path / "t.md")]) == 2
    assert "runs folder not found" in capsys.readouterr().err
    runs = tmp_path / "runs"
    run = make_run(runs, "0_flex_only", "flex_only", "tdgw", metrics(0.2, 0.1))
    assert ablation_main(["report", str(runs), "--table", "tdgw", "--out", str(tmp_path / "t.md")]) == 0
    out = capsys.readouterr().out
    assert "| w/o TDGW | `ablation/flex_only` | 0.2000 | 0.0070 |" in out and (tmp_path / "t.csv").is_file()
    (run / "eval").mkdir()
    (run / "eval" / "broken.json").write_text("{not json")
    with pytest.raises(ReportError, match=r"broken\.json: not an amm-eval result"):
        find_runs(runs)
    (run / "config_resolved.yaml").write_text("a: [unclosed")
    with pytest.raises(ReportError, match=r"config_resolved\.yaml: unreadable config"):
        find_runs(runs)


def test_task_function_returns_the_optimized_metric(monkeypatch, capsys):
    """What a Hydra sweeper gets back from a job: cfg.optimized_metric's value."""
    monkeypatch.setattr(train_mod, "train", lambda cfg: {"test/ave": 0.25, "val/ave": 0.5})
    task = train_mod._hydra_main  # hydra.main passes a given config straight to the function
    assert task(OmegaConf.create({"optimized_metric": "test/ave"})) == 0.25
    assert task(OmegaConf.create({"optimized_metric": None})) is None
    assert task(OmegaConf.create({})) is None
    assert task(OmegaConf.create({"optimized_metric": "test/rho_abn_2"})) is None
    assert "optimized_metric='test/rho_abn_2' was not logged" in capsys.readouterr().out
