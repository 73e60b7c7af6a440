"""The Hydra multirun command of one ablation table: one job per distinct model option of
the table's rows, tagged with the table (``ablation.table``) and the row (``ablation.row``,
set by the row's model option), in the paper's row order.

    python -m amm_lightning.train -m experiment=ablation/<tiny|curriculum> ablation.table=<t> \
        model=ablation/<row1>,ablation/<row2>,... [overrides]

Locally Hydra's basic launcher runs the jobs one after another in this process; with
``hydra/launcher=submitit_slurm`` (pip install ".[slurm]") each job is a SLURM array task.
Run folders: ``<paths.log_dir>/<task_name>/<table>_<time>/<job number>_<row>/``.
"""

from __future__ import annotations

import shlex
import subprocess
import sys

from .tables import get_table


def sweep_command(table: str, rows: list[str] | None = None, tiny: bool = False,
                  overrides: list[str] | tuple[str, ...] = (), python: str | None = None) -> list[str]:
    """argv of the table's multirun (rows: a subset of the table's row names)."""
    t = get_table(table)
    models = t.models(rows)
    experiment = "ablation/tiny" if tiny else "ablation/curriculum"
    return [python or sys.executable, "-m", "amm_lightning.train", "-m", f"experiment={experiment}",
            f"ablation.table={t.name}", "model=" + ",".join(f"ablation/{m}" for m in models), *overrides]


def run_sweep(cmd: list[str], cwd: str | None = None) -> int:
    print(shlex.join(cmd), flush=True)
    return subprocess.run(cmd, cwd=cwd).returncode
