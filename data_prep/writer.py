"""WebDataset shard writing per subset, and the subset manifest.

Tars are written with a fixed mtime, user and mode so the same input gives
byte-identical shards. A subset is written into a hidden folder next to its target
(OUT/.DM_..._train.partial-<pid>), manifest last, and published by renaming that
folder into place: a reader (which finds subsets by name) never sees shards without
their manifest, whether the run finishes, fails or is killed.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import tarfile
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from data_prep import schema

VERTEX_HISTOGRAM_EDGES = (0, 256, 512, 1024, 2048, 4096, 8192, 16384, 32768, 50000)
# hidden working folders of a run next to the subset folders (never a subset name)
PARTIAL_TAG = ".partial-"
OLD_TAG = ".old-"


class ShardTar:
    """One WebDataset shard: each sample field is a member <key>.<field>, fields in
    sorted order, owner amm:amm, mode 0444, mtime 0 (byte-stable). The same bytes as
    webdataset.TarWriter(mtime=0, user="amm", group="amm") writes, without importing
    webdataset (which imports torch: seconds per prep process)."""

    def __init__(self, path: str | Path):
        self._file = open(path, "wb", buffering=1 << 20)
        # PAX allows member names over 100 characters; a plain (not stream) tar on a
        # buffered file with large copy blocks: the same bytes in fewer, larger writes
        self._tar = tarfile.open(fileobj=self._file, mode="w", format=tarfile.PAX_FORMAT,
                                 copybufsize=1 << 22)

    def write(self, sample: dict[str, Any]) -> None:
        key = sample["__key__"]
        for field in sorted(sample):
            if field.startswith("_"):
                continue
            data = sample[field]
            info = tarfile.TarInfo(f"{key}.{field}")
            info.size, info.mtime, info.mode = len(data), 0, 0o444
            info.uname = info.gname = "amm"
            self._tar.addfile(info, io.BytesIO(data))

    def flush(self) -> None:
        """Push what was written so far to the file (the shard stays open)."""
        self._file.flush()

    def close(self) -> None:
        self._tar.close()
        self._file.close()


class SubsetWriter:
    """Writes one subset: rotating shards of at most max_samples samples or max_bytes
    bytes, then manifest.json (close), into a working folder; publish() then replaces
    OUT/<subset> with it."""

    def __init__(self, out_dir: str | Path, subset: str, max_samples: int = 1000,
                 max_bytes: int = 1 << 30):
        schema.parse_subset_name(subset)
        self.subset = subset
        self.target = Path(out_dir) / subset
        self.dir = Path(out_dir) / f".{subset}{PARTIAL_TAG}{os.getpid()}"
        if self.dir.exists():
            shutil.rmtree(self.dir)
        self.dir.mkdir(parents=True)
        self.max_samples, self.max_bytes = int(max_samples), int(max_bytes)
        self.shards: list[str] = []
        self.shard_samples: list[int] = []
        self.shard_bytes: list[int] = []
        self.vertex_counts: list[int] = []
        self.chunk_counts: Counter = Counter()
        self.total_bytes = 0
        self._tar: ShardTar | None = None
        self._size = 0

    def _next_shard(self) -> None:
        self._close_shard()
        name = schema.shard_pattern(self.subset) % len(self.shards)
        self._tar = ShardTar(self.dir / name)
        self.shards.append(name)
        self.shard_samples.append(0)
        self.shard_bytes.append(0)
        self._size = 0

    def _close_shard(self) -> None:
        if self._tar is not None:
            self._tar.close()
            self._tar = None

    def write(self, sample: dict[str, Any], meta: dict[str, Any]) -> None:
        """sample: an encode_sample() dict; meta: its metadata (for the statistics)."""
        size = sum(len(v) for k, v in sample.items() if not k.startswith("__"))
        if (self._tar is None or self.shard_samples[-1] >= self.max_samples
                or (self.shard_samples[-1] and self._size + size > self.max_bytes)):
            self._next_shard()
        self._tar.write(sample)
        self._size += size
        self.total_bytes += size
        self.shard_samples[-1] += 1
        self.shard_bytes[-1] += size
        self.vertex_counts.append(int(meta["N"]))
        self.chunk_counts[int(meta["num_chunks"])] += 1

    def close(self, prep_config: dict, rejected: list[dict], extra: dict | None = None) -> dict:
        self._close_shard()
        max_v, frames, split = schema.parse_subset_name(self.subset)
        edges = [e for e in VERTEX_HISTOGRAM_EDGES if e < max_v] + [max_v]
        counts, _ = np.histogram(np.asarray(self.vertex_counts, np.int64), bins=edges)
        manifest = {
            "schema_version": schema.SCHEMA_VERSION,
            "subset": self.subset,
            "max_vertices": max_v,
            "frames": frames,
            "split": split,
            "num_samples": int(sum(self.shard_samples)),
            "num_bytes": int(self.total_bytes),
            "shards": self.shards,
            "shard_samples": self.shard_samples,
            "vertex_histogram": {"edges": edges, "counts": counts.astype(int).tolist()},
            "chunk_histogram": {str(k): v for k, v in sorted(self.chunk_counts.items())},
            "prep_config": prep_config,
            "rejected": rejected,
            **(extra or {}),
        }
        write_json_atomic(self.dir / schema.MANIFEST_NAME, manifest)
        return manifest

    def publish(self) -> None:
        """Move the closed subset into place (call after close)."""
        replace_folder(self.dir, self.target)


def replace_folder(new: Path, target: Path) -> None:
    """Put the finished folder `new` at `target` by two renames: the old version is
    moved aside first and deleted after, so a reader finds one complete version (or,
    for the instant between the renames, none: a clear "no manifest" error)."""
    old = target.with_name(f".{target.name}{OLD_TAG}{os.getpid()}")
    if old.exists():
        shutil.rmtree(old)
    if target.exists() or target.is_symlink():
        os.rename(target, old)
    os.rename(new, target)
    if old.exists():
        shutil.rmtree(old)


def clean_stale_folders(out_dir: str | Path, pattern: str = ".DM_*") -> list[str]:
    """Remove what killed runs left next to the subsets (call under the exclusive
    output lock): working folders are deleted; a moved-aside old version whose target
    is missing (killed between the two renames) is put back. Returns what it did.
    ``pattern``: the hidden folders to look at (encode_latents: its own folder names)."""
    done = []
    for p in sorted(Path(out_dir).glob(pattern)):
        if not p.is_dir():
            continue
        name = p.name[1:]
        if PARTIAL_TAG in name:
            shutil.rmtree(p, ignore_errors=True)
            done.append(f"removed unfinished {p.name}")
        elif OLD_TAG in name:
            target = p.with_name(name.split(OLD_TAG)[0])
            if target.exists():
                shutil.rmtree(p, ignore_errors=True)
                done.append(f"removed old {p.name}")
            else:
                os.rename(p, target)
                done.append(f"restored {target.name} from {p.name}")
    return done


def write_json_atomic(path: str | Path, obj: Any) -> None:
    path = Path(path)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")  # per process: runs may overlap
    tmp.write_text(json.dumps(obj, indent=1, sort_keys=True) + "\n", encoding="utf-8")
    os.replace(tmp, path)

