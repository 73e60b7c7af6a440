"""Safe loading of user bundles (what `amm-export` writes, what `amm-eval` and sampling read).

A bundle is something people download and share, so loading one must never run code that
the bundle chose. The rules:

- The network is named by an exact class name looked up in ``NETWORK_REGISTRY`` (a fixed
  table filled by this package); no dotted name is ever imported or resolved, no nested
  object is ever instantiated.
- Every constructor keyword must be a field of the network's config dataclass (or a
  parameter of its constructor, for a network without one) and a plain JSON
  value (null, bool, int, float, str, list, dict) of the type its annotation allows;
  unknown names, Hydra keys (``_target_``, ``_args_``, ``_partial_``, ...) anywhere in the
  file, non-finite floats and deep nesting are refused.
- Weights are read only as safetensors, after checking the 8-byte header length against
  the file size and every tensor's byte range; a pickle (or anything else) is refused and
  never handed to ``torch.load``. Tensor names, shapes and dtypes must match the network,
  which is first built on the meta device and compared with the header (a config that does
  not fit its weights allocates nothing).

Every refusal is a ``BundleError`` with a one-line message naming the file and the problem;
the CLIs print it and exit with status 2 (``cli_errors``).

Layout (format_version 2)::

    config.json        {"format_version": 2,
                        "net": {"class": "DyMeshVAEFlex", "kwargs": {"preset": "tiny", ...}},
                        "ema": bool, "global_step": int, "source_checkpoint": str, ...}
    model.safetensors  the network's state_dict
    latent_stats.json  (+ latent_stats.safetensors) per-channel latent statistics, optional

format_version 1 bundles (``"net": {"_target_": "amm_lightning.models.dymesh_vae.DyMeshVAEFlex",
kwargs...}``) still load: the top-level ``_target_`` is compared as a whole string against a
fixed table of the names this package used to write (``LEGACY_TARGETS``), never imported.

Registering a network is one line: ``register_network("SGTT", SGTT)`` (allowed keywords and
types come from the network's config dataclass, ``cls.config_class``, or for a network
without one from the constructor signature; pass ``kwarg_types`` to narrow or override).
"""

from __future__ import annotations

import contextlib
import dataclasses
import inspect
import json
import math
import os
import sys
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import torch

# the weights side (safetensors checks, fitting a network to them) and BundleError live in
# bundle_weights.py; re-exported here, the module every caller imports
from amm_lightning.bundle_weights import (MAX_SAFETENSORS_HEADER, BundleError,  # noqa: F401
                                          _reject_constant, check_header_fits, check_safetensors_file,
                                          construction_budget, load_weights_into, read_safetensors)

BUNDLE_FORMAT_VERSION = 2
WEIGHTS_NAME = "model.safetensors"
CONFIG_NAME = "config.json"
LATENT_STATS_NAME = "latent_stats.json"
LATENT_STATS_WEIGHTS_NAME = "latent_stats.safetensors"

MAX_JSON_BYTES = 16 << 20  # a config or stats file is kilobytes; refuse a JSON bomb
MAX_JSON_DEPTH = 16
# JSON kinds an annotation admits; "any" = any plain JSON value
_JSON_KINDS = ("null", "bool", "int", "float", "str", "list", "dict")


# ----------------------------------------------------------------------------- registry


@dataclass(frozen=True)
class NetworkSpec:
    """What a bundle may build: the class, each allowed keyword's JSON kinds, the required ones."""

    name: str
    cls: type
    kwarg_kinds: dict[str, frozenset[str]]
    required: frozenset[str] = frozenset()

    @property
    def import_path(self) -> str:
        return f"{self.cls.__module__}.{self.cls.__qualname__}"


NETWORK_REGISTRY: dict[str, NetworkSpec] = {}

# format_version 1 wrote the Hydra target; these exact strings (and only these) map to a class
LEGACY_TARGETS: dict[str, str] = {
    "amm_lightning.models.dymesh_vae.DyMeshVAEFlex": "DyMeshVAEFlex",
}


def _annotation_kinds(ann: Any) -> frozenset[str] | None:
    """JSON kinds an annotation admits, or None when no JSON value fits it
    (an nn.Module, a callable, ...: such a keyword cannot come from a bundle)."""
    if ann is inspect.Parameter.empty or ann is Any:
        return frozenset({"any"})
    if ann is None or ann is type(None):
        return frozenset({"null"})
    origin = typing.get_origin(ann)
    if origin is typing.Union or (hasattr(types, "UnionType") and origin is types.UnionType):
        kinds: set[str] = set()
        for arg in typing.get_args(ann):
            sub = _annotation_kinds(arg)
            if sub:
                kinds |= sub
        # `Module | None`: only null would fit, which configures nothing -> not a bundle keyword
        return frozenset(kinds) if kinds - {"null"} else None
    if origin is typing.Literal:
        kinds = set()
        for v in typing.get_args(ann):
            kinds.add(_json_kind(v))
        return frozenset(kinds)
    base = origin or ann
    table = {bool: "bool", int: "int", float: "float", str: "str",
             list: "list", tuple: "list", dict: "dict"}
    if base in table:
        return frozenset({table[base]})
    try:
        import collections.abc as cabc

        if base in (cabc.Sequence, cabc.MutableSequence):
            return frozenset({"list"})
        if base in (cabc.Mapping, cabc.MutableMapping):
            return frozenset({"dict"})
    except TypeError:
        pass
    return None


def _keyword_params(cls: type) -> tuple[list[tuple[str, Any, bool]], dict[str, Any], str]:
    """(name, raw annotation, required) of each keyword a bundle could give ``cls``, the
    evaluated annotations, and where they come from. A network with a ``config_class``
    dataclass (DyMeshVAEFlex, SGTT) takes exactly that dataclass's fields as keywords;
    otherwise the constructor's named parameters count."""
    config_cls = getattr(cls, "config_class", None)
    if config_cls is not None and dataclasses.is_dataclass(config_cls):
        target, where = config_cls, f"{config_cls.__name__} field"
        params = [(f.name, f.type, f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING)
                  for f in dataclasses.fields(config_cls) if f.init]
    else:
        target, where = cls.__init__, f"{cls.__name__}.__init__ parameter"
        params = [(n, p.annotation, p.default is p.empty)
                  for n, p in list(inspect.signature(cls.__init__).parameters.items())[1:]  # skip self
                  if p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD, p.POSITIONAL_ONLY)]
    try:
        hints = typing.get_type_hints(target)
    except Exception:  # an annotation that does not evaluate: fall back to the raw ones
        hints = {}
    return params, hints, where


def register_network(name: str, cls: type,
                     kwarg_types: dict[str, Any] | None = None) -> NetworkSpec:
    """Admit ``cls`` under the exact name ``name``. The allowed keywords are the fields of
    ``cls.config_class`` (a dataclass) when it has one, else the constructor's named
    parameters, each only when a JSON value can satisfy its annotation (an ``nn.Module`` or
    callable is left out); ``kwarg_types`` ({name: annotation}) overrides an annotation."""
    params, hints, where = _keyword_params(cls)
    kinds: dict[str, frozenset[str]] = {}
    required = set()
    for pname, raw_ann, is_required in params:
        ann = (kwarg_types or {}).get(pname, hints.get(pname, raw_ann))
        k = _annotation_kinds(ann)
        if k is None:
            if is_required:
                raise TypeError(f"{cls.__name__}.{pname} is required but no JSON value fits {ann!r}")
            continue
        kinds[pname] = k
        if is_required:
            required.add(pname)
    for pname in kwarg_types or {}:
        if pname not in kinds:
            raise TypeError(f"register_network({name!r}): {pname!r} is not a JSON-typed {where} "
                            f"of {cls.__name__}")
    spec = NetworkSpec(name, cls, kinds, frozenset(required))
    NETWORK_REGISTRY[name] = spec
    return spec


def _register_builtin_networks() -> None:
    from amm_lightning.models.dymesh_vae import DyMeshVAEFlex

    register_network("DyMeshVAEFlex", DyMeshVAEFlex)
    from amm_lightning.models.sgtt import SGTT

    register_network("SGTT", SGTT)  # GEN-MODULE: the SGTT generator (modules/sgtt_module.py)


_register_builtin_networks()


def network_name_for_target(target: str, where: str = "config") -> str:
    """A Hydra ``_target_`` string of one of our configs -> its registry name, by whole-string
    comparison with the registered classes' import paths (export uses this; nothing is imported)."""
    for name, spec in NETWORK_REGISTRY.items():
        if target == spec.import_path:
            return name
    if target in LEGACY_TARGETS:
        return LEGACY_TARGETS[target]
    raise BundleError(f"{where}: network {target!r} is not a registered network "
                      f"(known: {sorted(NETWORK_REGISTRY)})")


# ----------------------------------------------------------------------------- JSON checks


# bool before int: True is an int in Python but not a JSON number
_JSON_TYPES = ((type(None), "null"), (bool, "bool"), (int, "int"), (float, "float"), (str, "str"),
               (list, "list"), (dict, "dict"))


def _json_kind(value: Any) -> str:
    return next((kind for t, kind in _JSON_TYPES if isinstance(value, t)), type(value).__name__)


def _is_reserved_key(key: str) -> bool:
    # Hydra's _target_/_args_/_partial_/_recursive_/_convert_ and anything shaped like them
    return len(key) >= 2 and key.startswith("_") and key.endswith("_")


def check_plain_json(value: Any, where: str, path: str = "", depth: int = 0,
                     allow_top_target: bool = False) -> None:
    """Refuse anything but plain JSON: non-JSON types, non-finite floats, deep nesting,
    non-string keys and Hydra keys at any depth."""
    if depth > MAX_JSON_DEPTH:
        raise BundleError(f"{where}: nesting deeper than {MAX_JSON_DEPTH} at {path or '<root>'}")
    kind = _json_kind(value)
    if kind not in _JSON_KINDS:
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
        return json.loads(text, parse_constant=_reject_constant)
    except UnicodeDecodeError as e:
        raise BundleError(f"{path}: {what} is not UTF-8 text ({e.reason} at byte {e.start})") from None
    except json.JSONDecodeError as e:
        raise BundleError(f"{path}: not valid JSON ({e.msg} at line {e.lineno} column {e.colno})") from None
    except (ValueError, RecursionError) as e:
        raise BundleError(f"{path}: not valid JSON ({type(e).__name__}: {e})") from None


# ----------------------------------------------------------------------------- network specs


def check_network_kwargs(name: str, kwargs: Any, where: str) -> dict:
    """Every keyword a constructor parameter of the registered class, of an allowed JSON kind."""
    spec = NETWORK_REGISTRY.get(name) if isinstance(name, str) else None
    if spec is None:
        raise BundleError(f"{where}: network class {name!r} is not registered "
                          f"(known: {sorted(NETWORK_REGISTRY)})")
    if not isinstance(kwargs, dict):
        raise BundleError(f"{where}: net kwargs must be a JSON object, got {_json_kind(kwargs)}")
    check_plain_json(kwargs, where, "net.kwargs")
    for k, v in kwargs.items():
        allowed = spec.kwarg_kinds.get(k)
        if allowed is None:
            raise BundleError(f"{where}: {name} has no keyword {k!r} "
                              f"(allowed: {', '.join(sorted(spec.kwarg_kinds))})")
        kind = _json_kind(v)
        ok = "any" in allowed or kind in allowed or (kind == "int" and "float" in allowed)
        if not ok:
            raise BundleError(f"{where}: {name} keyword {k!r} must be {'/'.join(sorted(allowed))}, "
                              f"got {kind} {v!r:.60}")
    missing = spec.required - set(kwargs)
    if missing:
        raise BundleError(f"{where}: {name} needs keyword(s) {sorted(missing)}")
    return dict(kwargs)


def parse_network_spec(net: Any, where: str, format_version: int = BUNDLE_FORMAT_VERSION
                       ) -> tuple[str, dict]:
    """config.json's "net" entry -> (registered class name, checked kwargs)."""
    if not isinstance(net, dict):
        raise BundleError(f"{where}: 'net' must be a JSON object, got {_json_kind(net)}")
    if format_version == 1 and "_target_" in net:
        target = net["_target_"]
        if not isinstance(target, str) or target not in LEGACY_TARGETS:
            raise BundleError(f"{where}: net _target_ {target!r:.120} is not a network this package "
                              f"wrote (format_version 1 admits exactly {sorted(LEGACY_TARGETS)})")
        check_plain_json(net, where, "net", allow_top_target=True)
        kwargs = {k: v for k, v in net.items() if k != "_target_"}
        return LEGACY_TARGETS[target], check_network_kwargs(LEGACY_TARGETS[target], kwargs, where)
    check_plain_json(net, where, "net")
    extra = set(net) - {"class", "kwargs"}
    if "class" not in net or extra:
        raise BundleError(f"{where}: 'net' must be {{\"class\": NAME, \"kwargs\": {{...}}}}"
                          + (f", unexpected keys {sorted(extra)}" if extra else ", 'class' missing"))
    return net["class"], check_network_kwargs(net["class"], net.get("kwargs", {}), where)


def build_network(name: str, kwargs: dict, where: str,
                  weights: tuple[Path, dict] | None = None) -> torch.nn.Module:
    """Construct a registered network from checked kwargs; its own errors become one line.
    ``weights``: (path, checked safetensors header). The network is first built on the meta
    device (no memory) under a budget the header sets, and its names, shapes and dtypes
    compared with the header, so a config that does not fit its weights (``width: 16384``,
    ``depth: 1000000``) is refused before anything is allocated."""
    kwargs = check_network_kwargs(name, kwargs, where)
    cls = NETWORK_REGISTRY[name].cls
    if weights is not None:
        path, header = weights
        with construction_budget(header, where, name), torch.device("meta"):
            probe = _construct(cls, kwargs, where, name)
        check_header_fits(header, probe.state_dict(), path, name)
        del probe
    return _construct(cls, kwargs, where, name)


def _construct(cls: type, kwargs: dict, where: str, name: str) -> torch.nn.Module:
    try:
        return cls(**kwargs)
    except BundleError:
        raise
    except Exception as e:  # a value the constructor rejects (e.g. width % heads != 0)
        raise BundleError(f"{where}: cannot build {name}: {type(e).__name__}: {e}") from None


# ----------------------------------------------------------------------------- bundles


@dataclass
class Bundle:
    path: Path
    config: dict                      # config.json as read (checked)
    net: torch.nn.Module              # built from the registry, weights loaded, eval mode
    net_class: str
    net_kwargs: dict
    latent_stats: dict | None = None  # latent_stats.json (checked), when present
    latent_stats_tensors: dict[str, torch.Tensor] = field(default_factory=dict)

    @property
    def format_version(self) -> int:
        return int(self.config["format_version"])


_META_TYPES = {"ema": (bool,), "global_step": (int,), "source_checkpoint": (str,)}


def read_bundle_config(bundle_dir: str | Path) -> tuple[dict, str, dict]:
    """Read and check config.json -> (config, class name, kwargs); builds nothing."""
    cfg_file = Path(bundle_dir) / CONFIG_NAME
    meta = read_json(cfg_file, "bundle config")
    if not isinstance(meta, dict):
        raise BundleError(f"{cfg_file}: must be a JSON object, got {_json_kind(meta)}")
    version = meta.get("format_version", 1)
    if isinstance(version, bool) or version not in (1, BUNDLE_FORMAT_VERSION):
        raise BundleError(f"{cfg_file}: format_version {version!r:.40} is not 1 or "
                          f"{BUNDLE_FORMAT_VERSION} (a newer amm_lightning wrote it?)")
    if "net" not in meta:
        raise BundleError(f"{cfg_file}: missing key 'net'")
    name, kwargs = parse_network_spec(meta["net"], str(cfg_file), version)
    rest = {k: v for k, v in meta.items() if k != "net"}
    check_plain_json(rest, str(cfg_file))
    for key, kinds in _META_TYPES.items():
        if key in meta and (not isinstance(meta[key], kinds) or
                            (kinds == (int,) and isinstance(meta[key], bool))):
            raise BundleError(f"{cfg_file}: {key!r} must be {kinds[0].__name__}, "
                              f"got {_json_kind(meta[key])}")
    meta = dict(meta, format_version=version)
    return meta, name, kwargs


def load_bundle(bundle_dir: str | Path, map_location: str = "cpu") -> Bundle:
    """Folder -> Bundle (network in eval mode). Raises BundleError for anything refused."""
    bundle = Path(bundle_dir)
    if not bundle.is_dir():
        raise BundleError(f"{bundle}: bundle folder not found")
    meta, name, kwargs = read_bundle_config(bundle)
    weights = bundle / WEIGHTS_NAME
    header = check_safetensors_file(weights)  # before building: a refused file costs no construction
    net = build_network(name, kwargs, str(bundle / CONFIG_NAME), weights=(weights, header))
    load_weights_into(net, weights, map_location)
    stats, stats_tensors = None, {}
    if (bundle / LATENT_STATS_NAME).is_file():
        stats = read_json(bundle / LATENT_STATS_NAME, "latent stats")
        if not isinstance(stats, dict):
            raise BundleError(f"{bundle / LATENT_STATS_NAME}: must be a JSON object")
        check_plain_json(stats, str(bundle / LATENT_STATS_NAME))
    if (bundle / LATENT_STATS_WEIGHTS_NAME).is_file():
        stats_tensors = read_safetensors(bundle / LATENT_STATS_WEIGHTS_NAME, map_location)
    if stats is not None:
        meta["latent_stats"] = stats
    return Bundle(bundle, meta, net.eval(), name, kwargs, stats, stats_tensors)


def write_bundle_config(out_dir: Path, name: str, kwargs: dict, **meta: Any) -> Path:
    """config.json in the current format (checked the way loading checks it), written atomically."""
    check_network_kwargs(name, kwargs, f"{out_dir / CONFIG_NAME}")
    doc = {"format_version": BUNDLE_FORMAT_VERSION, "net": {"class": name, "kwargs": kwargs}, **meta}
    check_plain_json(doc, str(out_dir / CONFIG_NAME))
    path = out_dir / CONFIG_NAME
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text(json.dumps(doc, indent=2, allow_nan=False))
    os.replace(tmp, path)
    return path


# ----------------------------------------------------------------------------- CLI helper


@contextlib.contextmanager
def cli_errors(prog: str, debug: bool = False) -> Iterator[None]:
    """Inside a CLI's main: a BundleError becomes `prog: error: <one line>` on stderr and exit
    status 2; with debug=True the traceback is shown instead."""
    try:
        yield
    except BundleError as e:
        if debug:
            raise
        print(f"{prog}: error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
