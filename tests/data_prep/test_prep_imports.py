"""Every data_prep module imports on its own, and data_prep does not pull in torch (a prep
worker on a CPU node needs none). Its import graph is checked for cycles in tests/test_import_graph.py."""

import importlib
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[2] / "data_prep"


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


@pytest.mark.parametrize("name", sorted(n for n in MODULES if not n.endswith("__main__")))
def test_every_module_imports(name):
    importlib.import_module(name)


def test_data_prep_does_not_import_torch():
    code = ("import sys, data_prep.cli, data_prep.pipeline, data_prep.synthetic; "
            "print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], cwd=PACKAGE.parent, capture_output=True,
                         text=True, timeout=120, check=True)
    assert out.stdout.strip() == "False"
