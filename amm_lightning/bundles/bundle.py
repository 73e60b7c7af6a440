"""The bundle folder: reading and checking config.json, loading a bundle (network built from
the registry, checked safetensors weights, latent statistics), writing config.json, and the
CLI wrapper that turns a refusal into one line and exit status 2. The rules are in the
package docstring (amm_lightning/bundles/__init__.py)."""

from __future__ import annotations

import contextlib
import json
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import torch

from amm_lightning.bundles.errors import BundleError, WrongNetworkError
from amm_lightning.bundles.jsonio import check_plain_json, json_kind, read_json
from amm_lightning.bundles.layout import (BUNDLE_FORMAT_VERSION, CONFIG_NAME, LATENT_STATS_NAME,
                                          LATENT_STATS_WEIGHTS_NAME, WEIGHTS_NAME)
from amm_lightning.bundles.registry import build_network, check_network_kwargs, parse_network_spec
from amm_lightning.bundles.weights import check_safetensors_file, load_weights_into, read_safetensors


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
        raise BundleError(f"{cfg_file}: must be a JSON object, got {json_kind(meta)}")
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
                              f"got {json_kind(meta[key])}")
    meta = dict(meta, format_version=version)
    return meta, name, kwargs


def load_bundle(bundle_dir: str | Path, map_location: str = "cpu", net_class: str | None = None) -> Bundle:
    """Folder -> Bundle (network in eval mode). Raises BundleError for anything refused;
    ``net_class``: the network it must hold (WrongNetworkError before any weight is read)."""
    bundle = Path(bundle_dir)
    if not bundle.is_dir():
        raise BundleError(f"{bundle}: bundle folder not found")
    meta, name, kwargs = read_bundle_config(bundle)
    if net_class is not None and name != net_class:
        raise WrongNetworkError(f"{bundle}: holds a {name}, not an {net_class} bundle", name)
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
