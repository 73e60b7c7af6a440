"""Build Lightning objects from Hydra config groups."""

from __future__ import annotations

import hydra
import lightning.pytorch as pl
from omegaconf import DictConfig


def _instantiate_group(cfg: DictConfig | None, kind: str) -> list:
    objs = []
    if not cfg:
        return objs
    if not isinstance(cfg, DictConfig):
        raise TypeError(f"{kind} config must be a mapping of name -> config, got {type(cfg)}")
    for name, sub in cfg.items():
        if isinstance(sub, DictConfig) and "_target_" in sub:
            objs.append(hydra.utils.instantiate(sub))
        elif sub is not None:
            raise ValueError(f"{kind} entry {name!r} has no _target_")
    return objs


def instantiate_callbacks(cfg: DictConfig | None) -> list[pl.Callback]:
    return _instantiate_group(cfg, "callbacks")


def instantiate_loggers(cfg: DictConfig | None) -> list:
    return _instantiate_group(cfg, "logger")
