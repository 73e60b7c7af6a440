"""Output-path rules shared by the CLIs that write results (amm-sample, amm-eval --generated,
encode_latents, data_prep): checked before anything is loaded, so that a careless path costs a
one-line refusal and never a user's file.

- An output never resolves to an input (symlinks and hard links included) and never lies
  inside an input folder (a bundle, a shard folder, a folder of meshes).
- Outputs do not collide with each other (two prompts cannot write one file).
- The parent of an output is a folder (or can be created under one) where a file can
  actually be created: probed with a temporary file, because permission bits say nothing
  for root or for /proc; missing folders are created only when the results are written.
- A file output is not an existing folder; a folder output is not an existing file.

Every refusal is an OutputPathError whose message is one line naming the flag and the path.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Iterable


class OutputPathError(ValueError):
    """An output path that would lose a file or cannot be written; one line."""


def _real(path: str | os.PathLike) -> Path:
    return Path(os.path.realpath(os.path.expanduser(str(path))))


def _same_file(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)  # hard links and bind mounts too
    except OSError:
        return False


def _is_within(path: Path, folder: Path) -> bool:
    return path == folder or folder in path.parents


def nearest_existing(path: Path) -> Path:
    """The path itself or its closest ancestor that exists."""
    p = path
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def probe_writable(folder: Path, flag: str, shown: str) -> None:
    """Create and delete a temporary file in ``folder`` (the nearest existing ancestor of an
    output); refuse when that fails."""
    try:
        fd, tmp = tempfile.mkstemp(prefix=".amm-probe-", dir=str(folder))
    except OSError as e:
        raise OutputPathError(f"{flag} {shown}: cannot write into {folder} "
                              f"({e.strerror or type(e).__name__})") from None
    os.close(fd)
    os.unlink(tmp)


def check_output(flag: str, path: str | os.PathLike, kind: str = "file", probed: set | None = None) -> Path:
    """One output path: ``kind`` "file" (must not be a folder) or "dir" (must not be a file).
    Its parent chain must reach an existing folder that accepts a new file (each folder is
    probed once per ``probed`` set)."""
    shown = str(path)
    p = Path(os.path.expanduser(str(path)))
    if kind == "file" and (shown.endswith(os.sep) or p.is_dir()):
        raise OutputPathError(f"{flag} {shown}: is a folder; give a file name")
    if kind == "dir" and p.exists() and not p.is_dir():
        raise OutputPathError(f"{flag} {shown}: is a file; give a folder")
    start = p if kind == "dir" else p.parent
    existing = nearest_existing(start.absolute())
    if not existing.is_dir():
        raise OutputPathError(f"{flag} {shown}: {existing} is a file, not a folder")
    if probed is None or existing not in probed:
        probe_writable(existing, flag, shown)
        if probed is not None:
            probed.add(existing)
    return p


def check_outputs(outputs: Iterable[tuple[str, str | os.PathLike, str]],
                  inputs: Iterable[tuple[str, str | os.PathLike]] = (),
                  input_dirs: Iterable[tuple[str, str | os.PathLike]] = (),
                  may_hold_inputs: bool = False) -> None:
    """``outputs`` (flag, path, "file"|"dir"); ``inputs`` (flag, file) that no output may be;
    ``input_dirs`` (flag, folder) that no output may be or lie inside; an output folder may
    hold an input folder only with ``may_hold_inputs`` (the writer names its files apart)."""
    inputs = [(f, _real(p)) for f, p in inputs]
    input_dirs = [(f, _real(p)) for f, p in input_dirs]
    seen: dict[Path, str] = {}
    probed: set[Path] = set()
    for flag, path, kind in outputs:
        check_output(flag, path, kind, probed)
        real = _real(path)
        for in_flag, src in inputs:
            if real == src or _same_file(real, src):
                raise OutputPathError(f"{flag} {path}: is the input {in_flag} {src}; "
                                      f"writing it would destroy the input")
        for in_flag, folder in input_dirs:
            if _is_within(real, folder) or _same_file(real, folder):
                raise OutputPathError(f"{flag} {path}: lies inside the input {in_flag} {folder}; "
                                      f"write the results elsewhere")
            if kind == "dir" and not may_hold_inputs and _is_within(folder, real):
                raise OutputPathError(f"{flag} {path}: holds the input {in_flag} {folder}; "
                                      f"write the results elsewhere")
        if real in seen:
            raise OutputPathError(f"{flag} {path}: the same file as {seen[real]}; "
                                  f"give the outputs different names")
        seen[real] = f"{flag} {path}"


class WrittenFiles:
    """Files (and folders) a command wrote; ``remove()`` deletes them after a failure, so no
    partial result is left behind (a file it replaced was replaced atomically, whole)."""

    def __init__(self):
        self.files: list[Path] = []
        self.dirs: list[Path] = []

    def make_parent(self, path: str | os.PathLike) -> None:
        missing = []
        p = Path(path).absolute().parent
        while not p.exists():
            missing.append(p)
            p = p.parent
        for d in reversed(missing):
            d.mkdir(exist_ok=True)
            self.dirs.append(d)

    def add(self, paths: Iterable[str | os.PathLike]) -> None:
        self.files.extend(Path(p) for p in paths)

    def remove(self) -> None:
        for f in self.files:
            try:
                f.unlink()
            except OSError:
                pass
        for d in reversed(self.dirs):
            try:
                d.rmdir()  # only when empty
            except OSError:
                pass


def check_latent_out(out: str | os.PathLike, bundle: str | os.PathLike, shards: list[str],
                     data_dir: str | None = None) -> None:
    """encode_latents --out: a latent root whose OUT/<subset> folders are written. Refused
    when it is or lies inside the VAE bundle or a shard folder, or when an OUT/<subset> is
    the raw shard folder itself (writing it would replace the raw manifest and shards)."""
    from amm_lightning.data.latent_shards import shard_folder
    from amm_lightning.data.sources import is_remote, resolve_shards

    urls = [u for spec in shards for u in resolve_shards(spec, data_dir)]
    folders = list(dict.fromkeys(shard_folder(u) for u in urls if not is_remote(u) and not u.startswith("pipe:")))
    dirs = [("--bundle", bundle)] + [("--shards", f) for f in folders]
    outputs = [("--out", out, "dir")] + [("--out", Path(out) / (Path(f).name or "latents"), "dir") for f in folders]
    check_outputs(outputs, (), dirs, may_hold_inputs=True)


def check_outputs_against(outputs: list[tuple[str, str | os.PathLike, str]], flag: str,
                          inputs: Iterable[str | os.PathLike]) -> None:
    """check_outputs with ``inputs`` given as one flag's files and folders (folders may sit
    inside an output folder, an output may not sit inside them)."""
    paths = [Path(p) for p in inputs]
    check_outputs(outputs, [(flag, p) for p in paths if not p.is_dir()],
                  [(flag, p) for p in paths if p.is_dir()], may_hold_inputs=True)
