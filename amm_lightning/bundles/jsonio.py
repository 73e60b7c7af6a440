"""Strict JSON for bundles: plain values only (no Hydra keys, no non-finite numbers, bounded
size and depth). Every refusal is a one-line BundleError naming the file."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from amm_lightning.bundles.errors import BundleError

MAX_JSON_BYTES = 16 << 20  # a config or stats file is kilobytes; refuse a JSON bomb
MAX_JSON_DEPTH = 16
# JSON kinds an annotation admits; "any" = any plain JSON value
JSON_KINDS = ("null", "bool", "int", "float", "str", "list", "dict")

# bool before int: True is an int in Python but not a JSON number
_JSON_TYPES = ((type(None), "null"), (bool, "bool"), (int, "int"), (float, "float"), (str, "str"),
               (list, "list"), (dict, "dict"))


def json_kind(value: Any) -> str:
    return next((kind for t, kind in _JSON_TYPES if isinstance(value, t)), type(value).__name__)



def reject_constant(name: str):
    """json.loads' parse_constant hook: NaN / Infinity are refused."""
    raise ValueError(f"non-finite number {name}")


def _is_reserved_key(key: str) -> bool:
    # Hydra's _target_/_args_/_partial_/_recursive_/_convert_ and anything shaped like them
    return len(key) >= 2 and key.startswith("_") and key.endswith("_")


def check_plain_json(value: Any, where: str, path: str = "", depth: int = 0,
                     allow_top_target: bool = False) -> None:
    """Refuse anything but plain JSON: non-JSON types, non-finite floats, deep nesting,
    non-string keys and Hydra keys at any depth."""
    if depth > MAX_JSON_DEPTH:
        raise BundleError(f"{where}: nesting deeper than {MAX_JSON_DEPTH} at {path or '<root>'}")
    kind = json_kind(value)
    if kind not in JSON_KINDS:
        raise BundleError(f"{where}: {path or '<root>'} is a {kind}, not a plain JSON value")
    if kind == "float" and not math.isfinite(value):
        raise BundleError(f"{where}: {path or '<root>'} is a non-finite number ({value})")
    if kind == "list":
        for i, v in enumerate(value):
            check_plain_json(v, where, f"{path}[{i}]", depth + 1)
    elif kind == "dict":
        for k, v in value.items():
            if not isinstance(k, str):
                raise BundleError(f"{where}: non-string key {k!r} at {path or '<root>'}")
            if _is_reserved_key(k) and not (allow_top_target and depth == 0 and k == "_target_"):
                raise BundleError(f"{where}: key {k!r} at {path or '<root>'} is refused "
                                  "(bundles name a registered class, they cannot instantiate objects)")
            check_plain_json(v, where, f"{path}.{k}" if path else k, depth + 1)


def read_json(path: Path, what: str = "JSON") -> Any:
    """Parse a small JSON file strictly (no NaN/Infinity, size and depth bounded)."""
    path = Path(path)
    if not path.is_file():
        raise BundleError(f"{path}: {what} file not found")
    size = path.stat().st_size
    if size == 0:
        raise BundleError(f"{path}: {what} file is empty")
    if size > MAX_JSON_BYTES:
        raise BundleError(f"{path}: {what} file is {size} bytes (more than {MAX_JSON_BYTES})")
    try:
        text = path.read_bytes().decode("utf-8")
        return json.loads(text, parse_constant=reject_constant)
    except UnicodeDecodeError as e:
        raise BundleError(f"{path}: {what} is not UTF-8 text ({e.reason} at byte {e.start})") from None
    except json.JSONDecodeError as e:
        raise BundleError(f"{path}: not valid JSON ({e.msg} at line {e.lineno} column {e.colno})") from None
    except (ValueError, RecursionError) as e:
        raise BundleError(f"{path}: not valid JSON ({type(e).__name__}: {e})") from None
