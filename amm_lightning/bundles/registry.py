"""The networks a bundle may build: an exact class name looked up in ``NETWORK_REGISTRY``
(nothing is imported or resolved from a bundle), each keyword checked against the network's
config dataclass (or constructor) annotations, construction on the meta device under the
weights' budget before anything is allocated."""

from __future__ import annotations

import dataclasses
import inspect
import types
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from amm_lightning.bundles.errors import BundleError
from amm_lightning.bundles.jsonio import check_plain_json, json_kind
from amm_lightning.bundles.layout import BUNDLE_FORMAT_VERSION
from amm_lightning.bundles.weights import check_header_fits, construction_budget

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


def annotation_kinds(ann: Any) -> frozenset[str] | None:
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
            sub = annotation_kinds(arg)
            if sub:
                kinds |= sub
        # `Module | None`: only null would fit, which configures nothing -> not a bundle keyword
        return frozenset(kinds) if kinds - {"null"} else None
    if origin is typing.Literal:
        kinds = set()
        for v in typing.get_args(ann):
            kinds.add(json_kind(v))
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
        k = annotation_kinds(ann)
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



def check_network_kwargs(name: str, kwargs: Any, where: str) -> dict:
    """Every keyword a constructor parameter of the registered class, of an allowed JSON kind."""
    spec = NETWORK_REGISTRY.get(name) if isinstance(name, str) else None
    if spec is None:
        raise BundleError(f"{where}: network class {name!r} is not registered "
                          f"(known: {sorted(NETWORK_REGISTRY)})")
    if not isinstance(kwargs, dict):
        raise BundleError(f"{where}: net kwargs must be a JSON object, got {json_kind(kwargs)}")
    check_plain_json(kwargs, where, "net.kwargs")
    for k, v in kwargs.items():
        allowed = spec.kwarg_kinds.get(k)
        if allowed is None:
            raise BundleError(f"{where}: {name} has no keyword {k!r} "
                              f"(allowed: {', '.join(sorted(spec.kwarg_kinds))})")
        kind = json_kind(v)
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
        raise BundleError(f"{where}: 'net' must be a JSON object, got {json_kind(net)}")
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
