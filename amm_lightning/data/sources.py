"""Where shards come from: resolving shard specs to URL lists, splitting them over
ranks and workers, and opening one URL (local, brace/glob, ``pipe:``, http, fsspec)."""

from __future__ import annotations

import glob
import json
import os
from typing import Iterable, Sequence
from urllib.parse import urlparse

import braceexpand
import webdataset as wds

from data_prep import schema

# schemes webdataset's gopen opens itself; anything else with "://" goes through fsspec
_GOPEN_SCHEMES = {"pipe", "http", "https", "sftp", "ftps", "scp", "gs", "ais", "hf", "htgs"}


def is_remote(url: str) -> bool:
    if url.startswith("pipe:"):
        return True
    scheme = urlparse(url).scheme
    return len(scheme) > 1 and scheme != "file"  # len > 1: "C:" is a drive, not a scheme


def is_subset_name(spec: str) -> bool:
    try:
        schema.parse_subset_name(spec)
        return True
    except ValueError:
        return False


def join_path(root: str, *parts: str) -> str:
    return "/".join([root.rstrip("/"), *parts]) if is_remote(root) else os.path.join(root, *parts)


def read_manifest(folder: str) -> dict | None:
    path = join_path(folder, schema.MANIFEST_NAME)
    if is_remote(folder):
        import fsspec

        try:
            with fsspec.open(path, "rb") as f:
                return json.loads(f.read().decode("utf-8"))
        except FileNotFoundError:
            return None
    if not os.path.isfile(path):
        return None
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise FileNotFoundError(f"{path}: not a readable manifest ({type(e).__name__}: {e})") from None


class DataFolderError(FileNotFoundError):
    """The data folder, or a subset in it, is missing or empty; the message is one line,
    ``<path>: <problem>`` (the data module adds what to run instead, see what_to_run).
    amm-train reports it as a user error (one line, exit 2)."""

    def __init__(self, message: str, empty: bool = False):
        super().__init__(message)
        self.empty = empty  # the subset exists but holds no samples


def missing_subset_problem(name: str, data_dir: str) -> str:
    """What is wrong when ``data_dir/name/manifest.json`` does not exist: the folder itself
    is missing, holds no subset at all, or holds others (named)."""
    if not os.path.isdir(data_dir):
        return f"{data_dir}: no such folder"
    held = sorted(d for d in os.listdir(data_dir)
                  if is_subset_name(d) and os.path.isfile(os.path.join(data_dir, d, schema.MANIFEST_NAME)))
    if not held:
        return f"{data_dir}: holds no shard subsets (no DM_*/{schema.MANIFEST_NAME})"
    shown = ", ".join(held[:6]) + (f", ... ({len(held)} in all)" if len(held) > 6 else "")
    return f"{os.path.join(data_dir, name)}: no such subset (the folder holds {shown})"


def what_to_run(spec, data_dir: str | None, empty: bool = False) -> str:
    """The command that makes the mesh subsets a spec names, for a DataFolderError's message
    (latent folders: SGTTDataModule names the encode_latents command itself)."""
    parts = [p.strip() for item in ([spec] if isinstance(spec, str) else list(spec))
             for p in str(item).split("::")]
    names = [p for p in parts if is_subset_name(p)]
    if empty:
        return ("data_prep splits by source file: give it more files (or name them with --val-sources / "
                "--test-sources), or point data.val / data.test at another subset")
    frames = sorted({schema.parse_subset_name(n)[1] for n in names})
    maxv = sorted({schema.parse_subset_name(n)[0] for n in names})
    return (f"make them with: python -m data_prep YOUR_FILES --out {data_dir} --windows "
            f"{' '.join(map(str, frames)) or 16} --subsets {' '.join(map(str, maxv)) or 4096}, "
            "or set data.data_dir to the folder that holds the DM_* subsets")


def _resolve_subset(name: str, data_dir: str | None) -> list[str]:
    """Shards of a subset folder, from its manifest only: data_prep publishes a subset
    together with its manifest, so a folder without one is unfinished (a killed or running
    prep) and its tars are never read."""
    if data_dir is None:
        raise FileNotFoundError(f"shard spec {name!r} is a subset name but data_dir is not set")
    folder = join_path(data_dir, name)
    manifest = read_manifest(folder)
    if manifest is None:
        hint = ("; its *.tar without a manifest are an unfinished data_prep run (rerun it, or name "
                "the tar files as a path/glob to read them anyway)"
                if not is_remote(folder) and glob.glob(os.path.join(glob.escape(folder), "*.tar")) else "")
        if not hint and not is_remote(folder):
            raise DataFolderError(missing_subset_problem(name, data_dir))
        raise FileNotFoundError(f"subset {name!r}: no {schema.MANIFEST_NAME} under {folder}{hint}")
    if not isinstance(manifest, dict) or not isinstance(manifest.get("shards", []), list):
        raise FileNotFoundError(f"subset {name!r}: {join_path(folder, schema.MANIFEST_NAME)} is not a "
                                f"subset manifest (no 'shards' list)")
    shards = [join_path(folder, s) for s in manifest.get("shards", [])]
    if not shards:
        raise DataFolderError(f"{folder}: subset {name} holds no samples ({schema.MANIFEST_NAME} lists "
                              "no shards; data_prep found no source for this split)", empty=True)
    if not is_remote(folder):
        missing = [s for s in shards if not os.path.isfile(s)]
        if missing:
            raise FileNotFoundError(f"subset {name!r}: manifest lists shards that do not "
                                    f"exist, e.g. {missing[0]} ({len(missing)} missing)")
    return shards


def manifest_sample_counts(urls: Sequence[str]) -> dict[str, int]:
    """url -> sample count that the manifest of the url's folder records for it (for the
    reader's check), for every url whose folder has a manifest with ``shard_samples``.
    ``pipe:`` urls have no folder and are left out."""
    by_folder: dict[str, list[str]] = {}
    for url in urls:
        if url.startswith("pipe:"):
            continue
        folder = url.rsplit("/", 1)[0] if is_remote(url) else os.path.dirname(url)
        by_folder.setdefault(folder, []).append(url)
    counts: dict[str, int] = {}
    for folder, members in by_folder.items():
        try:
            manifest = read_manifest(folder)
        except Exception:  # unreadable or not JSON: no counts to check (resolution reports it)
            continue
        if not isinstance(manifest, dict):
            continue
        shards, per_shard = manifest.get("shards"), manifest.get("shard_samples")
        if not isinstance(shards, list) or not isinstance(per_shard, list) or len(shards) != len(per_shard):
            continue
        known = {str(name): n for name, n in zip(shards, per_shard) if isinstance(n, int)}
        for url in members:
            name = url.rsplit("/", 1)[-1] if is_remote(url) else os.path.basename(url)
            if name in known:
                counts[url] = int(known[name])
    return counts


def _expand_pattern(spec: str, data_dir: str | None) -> list[str]:
    if is_remote(spec):
        return list(braceexpand.braceexpand(spec))
    if spec.startswith("file://"):
        spec = urlparse(spec).path
    if data_dir is not None and not os.path.isabs(spec) and not is_remote(data_dir):
        candidate = os.path.join(data_dir, spec)
        if glob.glob(candidate) or any(glob.glob(p) for p in braceexpand.braceexpand(candidate)):
            spec = candidate
    urls: list[str] = []
    for pattern in braceexpand.braceexpand(spec):
        if glob.has_magic(pattern):
            urls.extend(sorted(glob.glob(pattern)))
        elif os.path.isfile(pattern):
            urls.append(pattern)
        else:
            raise FileNotFoundError(f"shard {pattern!r} (from spec {spec!r}) does not exist")
    return urls


def resolve_shards(spec: str | Sequence[str], data_dir: str | None = None) -> list[str]:
    """Shard spec -> list of URLs. A spec is a subset name (``DM_4096v_16f_train``, read
    from ``data_dir/<name>/manifest.json``, which must exist), a path, glob or brace
    pattern (relative ones are tried under ``data_dir``), a remote URL (``s3://``,
    ``https://``, ``pipe:...``; braces expanded, not checked), a ``::``-joined string of
    those, or a list of any of these. Local specs that match nothing raise
    FileNotFoundError naming the spec, so a typo fails at setup instead of hanging."""
    specs = [spec] if isinstance(spec, str) else list(spec)
    urls: list[str] = []
    for item in specs:
        for part in str(item).split("::"):
            part = part.strip()
            if not part:
                continue
            found = (_resolve_subset(part, data_dir) if is_subset_name(part)
                     else _expand_pattern(part, data_dir))
            if not found:
                raise FileNotFoundError(f"no shards match {part!r}"
                                        + (f" (data_dir={data_dir})" if data_dir else ""))
            urls.extend(found)
    if not urls:
        raise FileNotFoundError(f"shard spec {spec!r} is empty")
    return urls


def open_url(url: str):
    """Binary read stream for one shard URL."""
    if is_remote(url) and urlparse(url).scheme not in _GOPEN_SCHEMES and not url.startswith("pipe:"):
        import fsspec  # s3://, gcs://, az://, ... (needs the matching fsspec backend installed)

        return fsspec.open(url, "rb").open()
    return wds.gopen(url, "rb")


def split_part(urls: list[str], part: int, nparts: int) -> tuple[list[str], tuple[int, int] | None]:
    """Give part ``part`` of ``nparts`` its share of shards. With at least ``nparts``
    shards, shards are dealt round-robin and no sample filter is needed. With fewer, every
    part reads all shards and keeps the samples whose index modulo ``nparts`` is its own:
    returns (urls, (part, nparts)) in that case, so every sample is read by exactly one part."""
    if nparts <= 1:
        return urls, None
    if len(urls) >= nparts:
        return urls[part::nparts], None
    return urls, (part, nparts)


def plan_split(urls: list[str], rank: int, world_size: int, worker: int, num_workers: int
               ) -> tuple[list[str], tuple[int, int] | None]:
    """Split first over ranks, then over the rank's workers. Returns this (rank, worker)'s
    shard list and an optional sample filter (keep sample i if i % n == k)."""
    mine, rank_filter = split_part(urls, rank, world_size)
    if rank_filter is None:
        return split_part(mine, worker, num_workers)
    # every rank reads every shard: split samples over all (rank, worker) slots at once
    if num_workers <= 1:
        return mine, rank_filter
    return mine, (rank * num_workers + worker, world_size * num_workers)


def select_every(samples: Iterable, sample_filter: tuple[int, int] | None):
    if sample_filter is None:
        yield from samples
        return
    k, n = sample_filter
    for i, s in enumerate(samples):
        if i % n == k:
            yield s
