"""Ablation tables of the paper (tables.py), their sweep command (sweep.py) and the report
that puts the runs' test metrics beside the paper's numbers (report.py):

    python -m amm_lightning.ablation tables [--write-configs]   (list; regenerate conf/model/ablation)
    python -m amm_lightning.ablation sweep hybrid [--tiny] [--rows a,b] [--print] [overrides]
    python -m amm_lightning.ablation report RUNS_DIR --table hybrid --out table.md
"""

from .tables import METRICS, TABLES, Row, Table, get_table

__all__ = ["METRICS", "TABLES", "Row", "Table", "get_table"]
