"""The WebDataset shard schema: the one contract between data_prep (writer) and
amm_lightning.data (reader). Both sides import this module; change it here only.

Layout on disk (one folder per subset, named after the paper's scheme)::

    OUT/DM_<maxv>v_<T>f_<split>/DM_<maxv>v_<T>f_<split>-000000.tar
    OUT/DM_<maxv>v_<T>f_<split>/manifest.json

One sample = one temporal window of one source clip. Tar members per sample:

    <key>.vertices.npy   (T, N, 3) float32 or float16, normalised coordinates
                         (centred on the frame-0 centroid, scaled into the unit cube)
    <key>.faces.npy      (M, 3) int32, 0 <= index < N, no degenerate/duplicate faces
    <key>.meta.json      dict with the META_FIELDS below

Original coordinates are ``vertices * scale + center``.
"""

from __future__ import annotations

import io
import json
import re
from dataclasses import dataclass
from typing import Any

import numpy as np

SCHEMA_VERSION = 1

VERTICES_KEY = "vertices.npy"
FACES_KEY = "faces.npy"
META_KEY = "meta.json"
SAMPLE_MEMBERS = (VERTICES_KEY, FACES_KEY, META_KEY)

# data_prep normalises every window into [-VERTEX_BOUND, VERTEX_BOUND]^3; the validator
# allows VERTEX_BOUND_TOLERANCE beyond it (float16 storage rounds by < 2.5e-4 there) and
# rejects anything further out as implausible, like NaN
VERTEX_BOUND = 0.5
VERTEX_BOUND_TOLERANCE = 1e-3

# frames per chunk of DyMeshVAE-Flex (the non-overlapping part L_S): the one definition on the
# data side; amm_lightning/data/collate.py checks it against the network's chunk stride
CHUNK_FRAMES = 16
WINDOW_FRAMES = (16, 32, 64)
SUBSET_MAX_VERTICES = (4096, 8192, 50000)
SPLITS = ("train", "val", "test")

# Required metadata fields and their types. Extra fields are allowed.
META_FIELDS: dict[str, type | tuple[type, ...]] = {
    "schema_version": int,
    "source": str,  # path of the raw file, relative to the prep input root where possible
    "source_id": str,  # identity used for splitting (never in two splits)
    "clip": str,  # animation clip name ("" when the file has one unnamed clip)
    "start": int,  # first frame of this window in the (capped, resampled) source clip
    "reversed": bool,  # reverse-order augmentation copy
    "fps": (int, float),
    "T": int,
    "N": int,
    "M": int,
    "num_chunks": int,  # ceil(T / CHUNK_FRAMES)
    "caption": str,
    "center": list,  # [3] floats, original-space centre
    "scale": (int, float),  # original-space size of the unit cube
    "licence": str,  # "" when unknown
    "synthetic": bool,
    "split": str,
    "subset": str,  # e.g. DM_4096v_16f_train
}

# optional: every phrasing of the clip's motion (two or more; the first is "caption")
OPTIONAL_CAPTIONS = "captions"

_SUBSET_RE = re.compile(r"^DM_(\d+)v_(\d+)f_(train|val|test)$")


def subset_name(max_vertices: int, frames: int, split: str) -> str:
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    return f"DM_{int(max_vertices)}v_{int(frames)}f_{split}"


def parse_subset_name(name: str) -> tuple[int, int, str]:
    """'DM_4096v_16f_train' -> (4096, 16, 'train')."""
    m = _SUBSET_RE.match(name)
    if not m:
        raise ValueError(f"not a subset name of the form DM_<maxv>v_<T>f_<split>: {name!r}")
    return int(m.group(1)), int(m.group(2)), m.group(3)


def shard_pattern(subset: str) -> str:
    """printf-style pattern for webdataset.ShardWriter inside the subset folder."""
    return f"{subset}-%06d.tar"


def num_chunks(frames: int) -> int:
    """A window's chunk count, ceil(T / CHUNK_FRAMES): the meta num_chunks of every shard."""
    return -(-int(frames) // CHUNK_FRAMES)


_KEY_BAD = re.compile(r"[^A-Za-z0-9_\-]+")


def sample_key(source_id: str, clip: str, start: int, frames: int, reversed_: bool) -> str:
    """Deterministic, tar-safe key. WebDataset splits member names at the first dot,
    so keys contain no dots."""
    base = f"{source_id}__{clip}" if clip else source_id
    base = _KEY_BAD.sub("-", base).strip("-") or "sample"
    return f"{base}__s{int(start):05d}_{int(frames)}f{'_rev' if reversed_ else ''}"


class SampleError(ValueError):
    """A sample that does not follow the schema (the message names key and problem)."""


@dataclass
class Sample:
    key: str
    vertices: np.ndarray  # (T, N, 3) float32
    faces: np.ndarray  # (M, 3) int64
    meta: dict[str, Any]


def npy_bytes(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array(buf, np.ascontiguousarray(a), allow_pickle=False)
    return buf.getvalue()


_NPY_HEADER = re.compile(rb"\{'descr': '([<|][fiu][1248])', 'fortran_order': False, 'shape': \(([0-9, ]*)\), \}")


def npy_load(data: bytes) -> np.ndarray:
    # fast path for what npy_bytes writes (numpy's own reader parses the header with
    # ast.literal_eval, a tenth of the loader's time per sample); anything else goes
    # through numpy with allow_pickle=False: an object array is rejected, never unpickled
    if data[:8] == b"\x93NUMPY\x01\x00" and len(data) >= 10:
        hlen = int.from_bytes(data[8:10], "little")
        m = _NPY_HEADER.match(data, 10, 10 + hlen)
        if m is not None:
            shape = tuple(int(d) for d in m.group(2).split(b",") if d.strip())
            dtype = np.dtype(m.group(1).decode())
            count = int(np.prod(shape)) if shape else 1
            if len(data) - 10 - hlen != count * dtype.itemsize:
                raise ValueError(f"npy payload is {len(data) - 10 - hlen} bytes, header says "
                                 f"{shape} x {dtype} = {count * dtype.itemsize}")
            return np.frombuffer(data, dtype, count, 10 + hlen).reshape(shape)
    return np.lib.format.read_array(io.BytesIO(data), allow_pickle=False)


def encode_sample(key: str, vertices: np.ndarray, faces: np.ndarray, meta: dict[str, Any],
                  vertex_dtype: str = "float32") -> dict[str, Any]:
    """Build the dict that ``webdataset.ShardWriter.write`` takes. Validates first."""
    if vertex_dtype not in ("float32", "float16"):
        raise ValueError(f"vertex_dtype must be float32 or float16, got {vertex_dtype!r}")
    meta = {"schema_version": SCHEMA_VERSION, **meta}
    validate(key, vertices, faces, meta)
    return {
        "__key__": key,
        VERTICES_KEY: npy_bytes(vertices.astype(vertex_dtype)),
        FACES_KEY: npy_bytes(faces.astype(np.int32)),
        META_KEY: json.dumps(meta, sort_keys=True).encode("utf-8"),
    }


def decode_sample(raw: dict[str, Any]) -> Sample:
    """Decode a raw webdataset sample (member name -> bytes). Raises SampleError."""
    key = raw.get("__key__", "?")
    where = f"{raw.get('__url__', '?')}:{key}"
    missing = [m for m in SAMPLE_MEMBERS if m not in raw]
    if missing:
        raise SampleError(f"{where}: missing members {missing}")
    try:
        vertices = npy_load(raw[VERTICES_KEY]).astype(np.float32)
        faces = npy_load(raw[FACES_KEY]).astype(np.int64)
        meta = json.loads(raw[META_KEY].decode("utf-8"))
    except Exception as e:  # corrupt member
        raise SampleError(f"{where}: unreadable member ({type(e).__name__}: {e})") from e
    validate(where, vertices, faces, meta)
    return Sample(key=key, vertices=vertices, faces=faces, meta=meta)


def window_start(raw: dict[str, Any]) -> int | None:
    """A raw sample's meta ``start`` without decoding its arrays (a filter's cheap look);
    None when it cannot be read (decode_sample then says what is wrong)."""
    try:
        start = json.loads(raw[META_KEY].decode("utf-8"))["start"]
    except Exception:
        return None
    return start if isinstance(start, int) and not isinstance(start, bool) else None


def validate(where: str, vertices: np.ndarray, faces: np.ndarray, meta: dict[str, Any]) -> None:
    """Shape, range and finiteness checks shared by writer and reader."""
    if vertices.ndim != 3 or vertices.shape[-1] != 3:
        raise SampleError(f"{where}: vertices must be (T, N, 3), got {vertices.shape}")
    if faces.ndim != 2 or faces.shape[-1] != 3:
        raise SampleError(f"{where}: faces must be (M, 3), got {faces.shape}")
    T, N, _ = vertices.shape
    if T < 1 or N < 3:
        raise SampleError(f"{where}: need T >= 1 and N >= 3, got T={T} N={N}")
    # max/min propagate NaN and keep +-Inf: one pass each, no temporary array
    lo, hi = float(vertices.min()), float(vertices.max())
    if not (np.isfinite(lo) and np.isfinite(hi)):
        raise SampleError(f"{where}: vertices contain NaN or Inf")
    peak = max(-lo, hi)
    if peak > VERTEX_BOUND + VERTEX_BOUND_TOLERANCE:
        raise SampleError(f"{where}: vertex coordinate {lo if -lo > hi else hi:.6g} outside the "
                          f"normalised range [-{VERTEX_BOUND}, {VERTEX_BOUND}] "
                          f"(tolerance {VERTEX_BOUND_TOLERANCE})")
    if faces.size and (faces.min() < 0 or faces.max() >= N):
        raise SampleError(f"{where}: face index out of range [0, {N})")
    if not isinstance(meta, dict):
        raise SampleError(f"{where}: meta.json is not an object")
    for name, typ in META_FIELDS.items():
        if name not in meta:
            raise SampleError(f"{where}: meta.json lacks field {name!r}")
        if not isinstance(meta[name], typ):
            raise SampleError(f"{where}: meta.json field {name!r} has type "
                              f"{type(meta[name]).__name__}")
    if (meta["T"], meta["N"], meta["M"]) != (T, N, faces.shape[0]):
        raise SampleError(f"{where}: meta T/N/M {meta['T']}/{meta['N']}/{meta['M']} do not "
                          f"match arrays {T}/{N}/{faces.shape[0]}")
    if meta["num_chunks"] != num_chunks(T):
        raise SampleError(f"{where}: meta num_chunks {meta['num_chunks']} != ceil(T/16)")
    caps = meta.get(OPTIONAL_CAPTIONS, [meta["caption"]])
    if not isinstance(caps, list) or not caps or not all(isinstance(c, str) for c in caps) \
            or caps[0] != meta["caption"]:
        raise SampleError(f"{where}: meta.json field {OPTIONAL_CAPTIONS!r} must be a list of strings whose "
                          f"first is the caption, got {caps!r:.120}")


MANIFEST_NAME = "manifest.json"
# manifest.json of one subset folder holds at least these fields
MANIFEST_FIELDS = (
    "schema_version",
    "subset",  # DM_<maxv>v_<T>f_<split>
    "num_samples",
    "shards",  # list of tar file names, relative to the subset folder
    "shard_samples",  # list of sample counts, one per shard (validation splitting)
    "vertex_histogram",  # {"edges": [...], "counts": [...]}
    "chunk_histogram",  # {"1": n, "2": n, ...}
    "prep_config",  # the options the prep run used
    "rejected",  # list of {"source": path, "reason": str}
)
