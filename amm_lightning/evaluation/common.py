"""What both evaluations share: file names made from sample keys, the JSON result file."""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path


def safe_name(key: str) -> str:
    """A sample key or file stem as a file name (anything but [A-Za-z0-9_.-] becomes '-')."""
    return re.sub(r"[^A-Za-z0-9_.\-]+", "-", key).strip("-") or "sample"


def usage_error(msg: str) -> int:
    """amm-eval's one-line refusal on stderr; -> its exit status, 2."""
    print(f"amm-eval: error: {msg}", file=sys.stderr)
    return 2


def write_json(target: str | None, result: dict) -> None:
    """The result document: to ``target``, on stdout for '-', nowhere for None."""
    if target == "-":
        print(json.dumps(result, indent=1, allow_nan=True))
    elif target:
        path = Path(target)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(result, indent=1, allow_nan=True))
