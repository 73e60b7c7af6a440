"""The shape of the code base (issue 20): no file over 500 lines and no function over 80
lines in amm_lightning/, data_prep/ and bench/ (tests aside), and the library packages
(Lightning modules, networks, bundles, data, I/O, evaluation) import no command module (a
module with a ``main``, a ``__main__`` block or a console script): commands parse arguments
and call the libraries, never the other way round."""

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("amm_lightning", "data_prep", "bench")
MAX_FILE_LINES = 500
MAX_FUNCTION_LINES = 80
LIBRARIES = ("amm_lightning.modules", "amm_lightning.models", "amm_lightning.flow", "amm_lightning.bundles",
             "amm_lightning.data", "amm_lightning.io", "amm_lightning.evaluation", "amm_lightning.render",
             "amm_lightning.utils")
# commands without a main of their own (amm-eval hands them its parsed arguments)
EXTRA_COMMANDS = {"amm_lightning.evaluate_generated"}


def _sources(packages=PACKAGES) -> list[Path]:
    return sorted(p for pkg in packages for p in (ROOT / pkg).rglob("*.py"))


def oversized(paths: list[Path]) -> list[str]:
    """'<file>: N lines' and '<file>:<line> <function>: N lines' for each one over the limits."""
    found = []
    for path in paths:
        text = path.read_text()
        n = len(text.splitlines())
        if n > MAX_FILE_LINES:
            found.append(f"{path}: {n} lines")
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                span = node.end_lineno - node.lineno + 1
                if span > MAX_FUNCTION_LINES:
                    found.append(f"{path}:{node.lineno} {node.name}: {span} lines")
    return found


def test_no_oversized_file_or_function():
    found = oversized(_sources())
    assert not found, "split by job:\n" + "\n".join(found)


def test_size_check_can_fail(tmp_path):
    body = "\n".join(f"    x{i} = {i}" for i in range(MAX_FUNCTION_LINES))
    (tmp_path / "long.py").write_text(f"def f():\n{body}\n" + "\n" * MAX_FILE_LINES)
    found = oversized([tmp_path / "long.py"])
    assert any("long.py:1 f: 81 lines" in f for f in found), found
    assert any(f.endswith(f"long.py: {MAX_FILE_LINES + MAX_FUNCTION_LINES + 1} lines") for f in found), found


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def command_modules() -> set[str]:
    scripts = re.findall(r'^[\w-]+\s*=\s*"([\w.]+):', (ROOT / "pyproject.toml").read_text(), re.M)
    found = set(scripts) | EXTRA_COMMANDS
    for path in _sources(("amm_lightning", "data_prep")):
        tree = ast.parse(path.read_text())
        has_main = any(isinstance(n, ast.FunctionDef) and n.name == "main" for n in tree.body)
        if has_main or path.name == "__main__.py" or '__name__ == "__main__"' in path.read_text():
            found.add(_module_name(path))
    return found


def imported_modules(path: Path, name: str | None = None) -> set[str]:
    """Every module an import in ``path`` (module ``name``) names, lazy ones inside functions too."""
    name = name or _module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                base = f"{anchor}.{base}" if base else anchor
            out |= {base} | {f"{base}.{a.name}" for a in node.names}
    return out


def test_libraries_import_no_command():
    commands = command_modules()
    assert {"amm_lightning.train", "amm_lightning.encode_latents", "amm_lightning.sample"} <= commands
    bad = []
    for path in _sources(("amm_lightning",)):
        name = _module_name(path)
        if name.startswith(LIBRARIES) and name not in commands:
            bad += [f"{name} imports {m}" for m in sorted(imported_modules(path) & commands)]
    assert not bad, "libraries must not import commands:\n" + "\n".join(bad)


@pytest.mark.parametrize("src, hit", [("from amm_lightning.encode_latents import main\n", True),
                                      ("def f():\n    from amm_lightning import sample\n", True),
                                      ("from amm_lightning.bundles import load_bundle\n", False)])
def test_command_import_check_can_fail(tmp_path, src, hit):
    probe = tmp_path / "probe.py"
    probe.write_text(src)
    assert bool(imported_modules(probe, "amm_lightning.modules.probe") & command_modules()) is hit


def private_imports(paths: list[Path]) -> list[str]:
    """'<file>:<line> <module>.<name>' for each `from <our module> import _name`."""
    found = []
    for path in paths:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and (node.level or (node.module or "").split(".")[0] in PACKAGES):
                found += [f"{path}:{node.lineno} {node.module}.{a.name}" for a in node.names
                          if a.name.startswith("_") and not a.name.startswith("__")]
    return found


def test_no_private_name_imported_across_files(tmp_path):
    found = private_imports(_sources())
    assert not found, "make the name public or keep it in its file:\n" + "\n".join(found)
    (tmp_path / "probe.py").write_text("from amm_lightning.bundles.jsonio import _x\n")
    assert private_imports([tmp_path / "probe.py"]), "the check must see a private import"
