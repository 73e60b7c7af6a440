"""Inputs of a preparation run: the SourceSpec of each file, frame folder or synthetic
clip, collected from files, folders and globs (sorted by name, each file once, also
over symlink loops)."""

from __future__ import annotations

import fnmatch
import glob
import hashlib
import os
import re
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Iterable, Iterator

from data_prep.captions import CAPTIONS_FILE
from data_prep.readers import INPUT_SUFFIXES, is_frame_folder, is_gltf_buffer

MAX_KEY_BASE = 80


@dataclass(frozen=True)
class SourceSpec:
    """One input: a file or frame folder (path) or a synthetic clip (synthetic)."""

    source: str  # unique name, relative to the input root where possible
    path: str | None = None
    synthetic: tuple | None = None  # (seed, index[, rest-mesh file]) for data_prep.synthetic

    @property
    def stem(self) -> str:
        p = PurePosixPath(self.source)
        return str(p.with_suffix("")) if p.suffix.lower() in INPUT_SUFFIXES else str(p)

    @property
    def key_base(self) -> str:
        base = re.sub(r"[^A-Za-z0-9_\-]+", "-", self.stem).strip("-") or "source"
        if len(base) > MAX_KEY_BASE:  # keep tar member names short and still unique
            digest = hashlib.sha1(self.source.encode()).hexdigest()[:8]
            base = f"{base[:MAX_KEY_BASE - 9]}-{digest}"
        return base

    @property
    def cache_name(self) -> str:
        return hashlib.sha1(self.source.encode("utf-8")).hexdigest()[:24]


def walk_dirs(root: Path) -> Iterator[tuple[Path, list[str], list[str]]]:
    """Depth-first, sorted (folder, subfolder names, file names), like os.walk top-down
    (the caller may prune the subfolder list in place). Folder symlinks are followed,
    but every real folder is entered once, so a symlink loop ends the descent."""
    seen: set[tuple[int, int]] = set()
    stack = [Path(root)]
    while stack:
        folder = stack.pop()
        try:
            st = folder.stat()
            if (st.st_dev, st.st_ino) in seen:
                continue
            seen.add((st.st_dev, st.st_ino))
            entries = sorted(os.scandir(folder), key=lambda e: e.name)
        except OSError:  # vanished, unreadable or a dangling link: nothing to collect
            continue
        dirs, files = [], []
        for e in entries:
            try:
                (dirs if e.is_dir() else files).append(e.name)
            except OSError:
                continue
        yield folder, dirs, files
        stack.extend(folder / d for d in reversed(dirs))


def expand_glob(pattern: str) -> list[Path]:
    """glob.glob(pattern, recursive=True) without its loop: `**` descends through
    walk_dirs, so a symlink loop below the pattern terminates. Hidden names match
    only a part that starts with a dot, as in glob."""
    parts = Path(pattern).parts
    fixed = next(i for i, part in enumerate(parts + ("*",)) if glob.has_magic(part))
    root = Path(*parts[:fixed]) if fixed else Path(".")
    return sorted(set(_glob_parts(root, list(parts[fixed:]))))


def _glob_parts(base: Path, pats: list[str]) -> Iterator[Path]:
    if not pats:
        yield base
        return
    head, rest = pats[0], pats[1:]
    if head == "**":
        for folder, dirs, files in walk_dirs(base):
            dirs[:] = [d for d in dirs if not d.startswith(".")]
            if rest:
                yield from _glob_parts(folder, rest)
            else:
                yield folder
                yield from (folder / f for f in files if not f.startswith("."))
        return
    if not glob.has_magic(head):
        p = base / head
        if p.is_dir() if rest else p.exists():
            yield from _glob_parts(p, rest)
        return
    try:
        names = sorted(os.listdir(base))
    except OSError:
        return
    for name in names:
        if name.startswith(".") and not head.startswith("."):
            continue
        if fnmatch.fnmatch(name, head) and (not rest or (base / name).is_dir()):
            yield from _glob_parts(base / name, rest)


def collect_sources(inputs: Iterable[str | Path]) -> tuple[list[SourceSpec], list[dict], list[Path]]:
    """Expand files, folders and globs into sources (sorted by name).
    Returns (sources, rejected inputs, caption sidecars found next to the inputs)."""
    found: dict[str, SourceSpec] = {}
    rejected: list[dict] = []
    sidecars: list[Path] = []

    def add(path: Path, name: str) -> None:
        name = name.replace(os.sep, "/")
        if name in found and found[name].path != str(path.resolve()):
            name = str(path.resolve()).replace(os.sep, "/")
        found[name] = SourceSpec(name, str(path.resolve()))

    for item in inputs:
        item = str(item)
        paths = expand_glob(item) if glob.has_magic(item) else [Path(item)]
        if not paths:
            rejected.append({"source": item, "clip": "", "reason": "no file matches"})
        for p in paths:
            if p.is_dir():
                if (p / CAPTIONS_FILE).is_file():
                    sidecars.append(p / CAPTIONS_FILE)
                if is_frame_folder(p):
                    add(p, p.name)
                    continue
                for root_p, dirs, files in walk_dirs(p):
                    if root_p != p and is_frame_folder(root_p):
                        add(root_p, str(root_p.relative_to(p)))
                        dirs[:] = []
                        continue
                    for f in files:
                        fp = root_p / f
                        if fp.suffix.lower() in INPUT_SUFFIXES and not is_gltf_buffer(fp):
                            add(fp, str(fp.relative_to(p)))
            elif p.is_file():
                if (p.parent / CAPTIONS_FILE).is_file():
                    sidecars.append(p.parent / CAPTIONS_FILE)
                add(p, p.name)
            else:
                rejected.append({"source": str(p), "clip": "", "reason": "no such file or folder"})
    sidecars = sorted(set(sidecars))
    return [found[k] for k in sorted(found)], rejected, sidecars
