"""Progress lines when stdout is a log file, and the Slurm array script end to end."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np

from data_prep.cli import LineReport
from data_prep.pipeline import Progress
from data_prep.synthetic import make_clip

REPO = Path(__file__).resolve().parents[2]
SBATCH = REPO / "slurm" / "prep_array.sbatch"
SMALL = ["--windows", "16", "--subsets", "4096"]


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def test_line_report_every_n_sources_or_s_seconds(capsys):
    clock = Clock()
    report = LineReport(every=3, seconds=10.0, clock=clock)
    p = Progress("stage", 2, 12)  # 2 sources finished in an earlier run
    report(p)
    for i in range(10):
        clock.t += 1.0 if i < 6 else 20.0  # the last sources are slow
        p.done += 1
        p.accepted += 1
        p.windows += 4
        report(p)
    report(Progress("assemble", 0, 40))
    report(Progress("assemble", 30, 40, item="DM_4096v_16f_train", item_done=30))
    report(Progress("assemble", 40, 40, item="DM_4096v_16f_val", item_done=10))
    report(Progress("assemble", 40, 40, item="DM_4096v_16f_test", item_done=0))
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "amm-prep: staging 12 sources (2 finished before)"
    staged = [int(re.search(r"staged (\d+)/12", x).group(1)) for x in lines if "staged" in x]
    # every 3 sources while fast (5, 8), then every 20 s > 10 s, and the end
    assert staged == [5, 8, 9, 10, 11, 12]
    assert "accepted 3  rejected 0  windows 12; 1.00 sources/s, 3s, eta 7s" in lines[1]
    # each subset's own count; an empty one says so instead of the running total's 100%
    assert lines[-4:] == ["amm-prep: writing 40 samples",
                          "amm-prep: wrote DM_4096v_16f_train: 30 samples; 30/40 of all written (75%), 0s",
                          "amm-prep: wrote DM_4096v_16f_val: 10 samples; 40/40 of all written (100%), 0s",
                          "amm-prep: wrote DM_4096v_16f_test: 0 samples (empty: no source in this split); "
                          "40/40 of all written (100%), 0s"]


def test_cli_prints_progress_lines_when_stdout_is_not_a_terminal(tmp_path):
    out = subprocess.run([sys.executable, "-m", "data_prep", "--synthetic", "5", "--out",
                          str(tmp_path / "o"), "--progress-every", "2", *SMALL],
                         cwd=REPO, capture_output=True, text=True, timeout=180, check=True)
    lines = out.stdout.splitlines()
    assert lines[0] == "amm-prep: staging 5 sources (0 finished before)"
    assert [x.split()[2] for x in lines if x.startswith("amm-prep: staged")] == ["2/5", "4/5", "5/5"]
    assert any(x.startswith("amm-prep: wrote DM_4096v_16f_train: ") for x in lines)
    assert any(x.startswith("done in ") for x in lines)  # the summary follows
    quiet = subprocess.run([sys.executable, "-m", "data_prep", "--synthetic", "5", "--out",
                            str(tmp_path / "o"), "-q", *SMALL],
                           cwd=REPO, capture_output=True, text=True, timeout=180, check=True)
    assert quiet.stdout == ""
    as_json = subprocess.run([sys.executable, "-m", "data_prep", "--synthetic", "5", "--out",
                              str(tmp_path / "o"), "--json", *SMALL],
                             cwd=REPO, capture_output=True, text=True, timeout=180, check=True)
    assert json.loads(as_json.stdout)["skipped_finished"] == 5
    assert "amm-prep: staging 5 sources (5 finished before)" in as_json.stderr


def test_sbatch_logs_where_slurm_can_open_the_file():
    text = SBATCH.read_text()
    (output,) = re.findall(r"^#SBATCH --output=(\S+)$", text, re.M)
    # Slurm opens --output before the script runs: no folder the script would create
    assert "/" not in output
    assert "mkdir" not in text.split("#SBATCH --output")[1]
    assert not re.search(r"^\s*python .* -q\b", text, re.M)  # progress lines stay on


def test_sbatch_array_then_assemble_runs(tmp_path):
    raw = tmp_path / "raw"
    raw.mkdir()
    for i in range(4):
        m = make_clip(0, i)
        np.savez(raw / f"clip{i}.npz", vertices=m.vertices, faces=m.faces, fps=m.fps)
    out = tmp_path / "shards"
    env = dict(os.environ, PATH=f"{Path(sys.executable).parent}:{os.environ['PATH']}",
               SLURM_CPUS_PER_TASK="1", SLURM_ARRAY_TASK_COUNT="2", PREP_ARGS=" ".join(SMALL))
    env.pop("VENV", None)
    logs = []
    for task in ("0", "1", None):
        e = dict(env, SLURM_JOB_ID=f"7{task or 'a'}")
        if task is None:
            e["ASSEMBLE"] = "1"
        else:
            e["SLURM_ARRAY_TASK_ID"] = task
        run = subprocess.run(["bash", str(SBATCH), str(raw), str(out)], cwd=REPO, env=e,
                             capture_output=True, text=True, timeout=180)
        assert run.returncode == 0, run.stderr
        logs.append(run.stdout)
    assert all("amm-prep: staging 2 sources" in log for log in logs[:2])
    assert "amm-prep: staging 4 sources (4 finished before)" in logs[2]
    assert "amm-prep: wrote DM_4096v_16f_train" in logs[2]
    summary = json.loads((out / "prep_summary.json").read_text())
    assert summary["skipped_finished"] == 4 and summary["samples_written"] > 0
