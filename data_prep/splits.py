"""Train / val / test assignment by source identity (a source never spans two splits).

A source identity goes to test when sha1(identity) maps below test_fraction, to val
below test_fraction + val_fraction, else train. Identities named in val_sources /
test_sources are forced there. If a split then has fewer than min_val_sources /
min_test_sources identities, the train identities with the smallest hash are moved
into it, as long as train keeps at least one; this keeps a tiny corpus (a demo) from
ending up without a validation set. The result depends only on the set of
identities in the run.
"""

from __future__ import annotations

import hashlib
import re
from typing import Iterable

from data_prep.process import PrepConfig

SPLITS_NAME = "splits.json"


def identity_of(spec_stem: str, cfg: PrepConfig) -> str:
    """The split identity of a source: identity_regex's group (or match) on its stem."""
    if cfg.identity_regex:
        m = re.search(cfg.identity_regex, spec_stem)
        if m:
            return m.group(1) if m.groups() else m.group(0)
    return spec_stem


def _unit_hash(identity: str) -> float:
    return int(hashlib.sha1(identity.encode("utf-8")).hexdigest()[:12], 16) / 16 ** 12


def assign_splits(identities: Iterable[str], cfg: PrepConfig) -> dict[str, str]:
    """identity -> "train" | "val" | "test" (the rule in the module docstring)."""
    ids = sorted(set(identities))
    forced_val, forced_test = set(cfg.val_sources), set(cfg.test_sources)
    split: dict[str, str] = {}
    for ident in ids:
        h = _unit_hash(ident)
        if ident in forced_test:
            split[ident] = "test"
        elif ident in forced_val:
            split[ident] = "val"
        elif h < cfg.test_fraction:
            split[ident] = "test"
        elif h < cfg.test_fraction + cfg.val_fraction:
            split[ident] = "val"
        else:
            split[ident] = "train"
    for name, minimum in (("val", cfg.min_val_sources), ("test", cfg.min_test_sources)):
        have = sum(1 for s in split.values() if s == name)
        train = sorted((i for i, s in split.items() if s == "train"), key=_unit_hash)
        while have < minimum and len(train) > 1:
            split[train.pop(0)] = name
            have += 1
    return split
