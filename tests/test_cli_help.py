"""--help shows each option's default (issue 22), without "(default: None)" / "(default:
False)" noise on required options and flags."""
from __future__ import annotations

import re

import pytest


def _help_of_encode_latents(capsys) -> str:
    from amm_lightning.encode_latents import main

    with pytest.raises(SystemExit):
        main(["--help"])
    return capsys.readouterr().out


def test_help_shows_defaults(capsys):
    from amm_lightning.evaluate import build_parser as eval_parser
    from amm_lightning.export import build_parser as export_parser
    from data_prep.cli import build_parser as prep_parser

    texts = {"amm-prep": prep_parser().format_help(), "amm-eval": eval_parser().format_help(),
             "amm-export": export_parser().format_help(), "encode_latents": _help_of_encode_latents(capsys)}
    flat = {k: " ".join(v.split()) for k, v in texts.items()}
    assert "worker processes (default: 1)" in flat["amm-prep"]
    assert "window sizes, e.g. --windows 16 32 64 (or 16,32,64) (default: (16, 32, 64))" in flat["amm-prep"]
    assert "samples per batch (default: 4)" in flat["amm-eval"]
    assert "samples per batch (default: 8)" in flat["encode_latents"]
    assert "--overwrite replace what --out already holds" in flat["amm-export"]
    for name, text in flat.items():
        assert not re.search(r"\(default: (None|False)\)", text), f"{name}: {text}"
