"""The import graphs have no cycle: data_prep counting every import (a lazy import still ties two
modules together), amm_lightning counting module-level imports (the ones that decide import
order; a lazy import inside a function is how a module reaches a later stage on demand). The
one-way data flow holds: data_prep never imports amm_lightning, and nothing under
amm_lightning/models or amm_lightning/flow imports Lightning, the Lightning modules or data_prep
(the networks load from a bundle without the data pipeline; the chunk contract between the two
is checked in amm_lightning/data/collate.py)."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _modules(package: str) -> dict[str, Path]:
    out = {}
    for p in sorted((ROOT / package).rglob("*.py")):
        parts = p.relative_to(ROOT).with_suffix("").parts
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = p
    return out


MODULES = _modules("amm_lightning")
PREP_MODULES = _modules("data_prep")


def _imports(name: str, path: Path, top_level_only: bool, modules: dict[str, Path] = MODULES) -> set[str]:
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    tree = ast.parse(path.read_text())
    nodes = tree.body if top_level_only else list(ast.walk(tree))
    found = set()
    for node in nodes:
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                base = f"{anchor}.{base}" if base else anchor
            # `from pkg import mod` imports the module pkg.mod when it exists
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
        else:
            continue
        found |= {t for t in targets if t != name}
    return found


def _assert_acyclic(graph: dict[str, set[str]]) -> None:
    state: dict[str, int] = {}  # 1 = on the current path, 2 = done

    def visit(node, path):
        state[node] = 1
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                pytest.fail("import cycle: " + " -> ".join(path[path.index(nxt):] + [nxt]))
            if nxt not in state:
                visit(nxt, path + [nxt])
        state[node] = 2

    for n in sorted(graph):
        if n not in state:
            visit(n, [n])


def test_no_module_level_import_cycle():
    graph = {n: {t for t in _imports(n, p, True) if t in MODULES} for n, p in MODULES.items()}
    assert graph["amm_lightning.train"]  # the parser sees imports at all
    _assert_acyclic(graph)


def test_no_import_cycle_among_data_prep_modules():
    graph = {n: {t for t in _imports(n, p, False, PREP_MODULES) if t in PREP_MODULES}
             for n, p in PREP_MODULES.items()}
    assert graph["data_prep.cli"]
    _assert_acyclic(graph)


def test_cycle_check_can_fail():
    with pytest.raises(pytest.fail.Exception, match="a -> b -> a"):
        _assert_acyclic({"a": {"b"}, "b": {"a"}})


def test_one_way_data_flow():
    for name, path in PREP_MODULES.items():
        bad = {t for t in _imports(name, path, False, PREP_MODULES) if t.split(".")[0] == "amm_lightning"}
        assert not bad, f"{name} imports {bad}: data_prep is upstream of amm_lightning"
    for name, path in MODULES.items():
        if name.startswith(("amm_lightning.models", "amm_lightning.flow")):
            bad = {t for t in _imports(name, path, False)
                   if t.split(".")[0] in ("lightning", "pytorch_lightning", "data_prep")
                   or t.startswith("amm_lightning.modules")}
            assert not bad, f"{name} imports {bad}: networks and the flow stay plain torch"


def test_import_rule_check_can_fail(tmp_path):
    """The parser sees a lazy data_prep import inside a function (what the rule above refuses)."""
    src = tmp_path / "probe.py"
    src.write_text("def f():\n    from data_prep.schema import CHUNK_FRAMES\n    return CHUNK_FRAMES\n")
    assert "data_prep.schema" in _imports("amm_lightning.models.probe", src, False)
    assert not _imports("amm_lightning.models.probe", src, True)
