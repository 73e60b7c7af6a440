"""Every `python -m amm_lightning.ablation ...` line written in the configs, docs and README
uses only options the command has (issue 22: a config named a `--run` flag that never existed)."""
from __future__ import annotations

import re
from pathlib import Path

from amm_lightning.ablation.__main__ import build_parser

REPO = Path(__file__).resolve().parents[2]


def documented_commands() -> list[tuple[str, list[str]]]:
    found = []
    files = [*REPO.glob("conf/**/*.yaml"), *REPO.glob("docs/*.md"), REPO / "README.md",
             *REPO.glob("amm_lightning/ablation/*.py")]
    for path in files:
        text = path.read_text().replace("\\\n", " ")
        for m in re.finditer(r"python -m amm_lightning\.ablation ([^\n`#]*)", text):
            words = [w for w in m.group(1).replace("[", " ").replace("]", " ").split() if w != "|"]
            found.append((f"{path.relative_to(REPO)}: {m.group(0)}", words))
    return found


def test_documented_ablation_commands_use_existing_options():
    commands = documented_commands()
    assert len(commands) >= 5, commands
    parser = build_parser()
    subcommands = parser._subparsers._group_actions[0].choices  # name -> sub-parser
    checked = 0
    for where, words in commands:
        if not words or words[0] not in subcommands:
            continue  # prose such as "python -m amm_lightning.ablation {tables,sweep,report}"
        known = subcommands[words[0]]._option_string_actions
        unknown = [w.split("=")[0] for w in words[1:] if w.startswith("-") and w.split("=")[0] not in known]
        assert not unknown, f"{where}: unknown option(s) {unknown}"
        checked += 1
    assert checked >= 5
