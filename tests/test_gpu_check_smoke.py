"""bench/gpu_check.py's smoke mode (--device cpu --tiny) runs every row of the GPU check on tiny
sizes, so the script a GPU machine runs unattended is known to work before it gets there."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "bench"


@pytest.fixture()
def gpu_check(monkeypatch):
    monkeypatch.syspath_prepend(str(BENCH))
    import gpu_check

    monkeypatch.setattr(gpu_check, "ROWS", [])
    return gpu_check


def test_smoke_mode_fills_every_row(gpu_check, capsys):
    assert gpu_check.main(["--device", "cpu", "--tiny", "--repeats", "1", "--sample-steps", "1"]) == 0
    rows = gpu_check.ROWS
    assert [r[0] for r in rows] == ["vae step"] * 4 + ["plta flex"] + ["sgtt sample"] * 3 + ["50K forward"]
    assert all(r[2] != "FAIL" for r in rows), rows
    assert all("ms/step" in r[2] for r in rows[:4]) and "ms/CFG step" in rows[5][2]
    assert "9 of 9 rows ok" in capsys.readouterr().out


def test_a_failing_row_is_reported_and_fails_the_run(gpu_check, monkeypatch, capsys):
    def broken(*a, **k):
        raise RuntimeError("CUDA error: out of memory")

    monkeypatch.setattr(gpu_check, "vae_step", broken)
    monkeypatch.setattr(gpu_check, "sgtt_sample", lambda *a, **k: ("1 ms/CFG step", "stub"))
    monkeypatch.setattr(gpu_check, "forward_50k", lambda *a, **k: ("1 s forward", "stub"))
    assert gpu_check.main(["--device", "cpu", "--tiny"]) == 1
    out = capsys.readouterr().out
    assert "FAIL" in out and "out of memory" in out and "4 FAILED" in out


def test_cuda_requested_without_cuda_is_one_line(gpu_check, monkeypatch, capsys):
    monkeypatch.setattr(gpu_check.torch.cuda, "is_available", lambda: False)
    assert gpu_check.main(["--device", "cuda"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("gpu_check: error:") and len(err.strip().splitlines()) == 1
