"""Released DyMesh `.bin` files: pickled dicts of vertices, faces and caption.

A pickle can run arbitrary code when loaded, so these files go through
`RestrictedUnpickler`, which resolves only plain containers and the numpy helpers
needed to rebuild an ndarray. Anything else (os.system, eval, subprocess, ...) is
rejected before it can be called: `find_class` is the only door to a callable.
"""

from __future__ import annotations

import io
import pickle
from pathlib import Path

from data_prep.types import AnimatedMesh, ReadError, mesh_arrays

# (module, name) pairs a DyMesh pickle may reference. Protocol 2+ pickles build
# lists, dicts, tuples, strings and numbers with opcodes, never via find_class.
ALLOWED_GLOBALS = frozenset({
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"),
    ("numpy._core.multiarray", "scalar"),
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
    # protocol-2 pickles rebuild an array's raw bytes as _codecs.encode(text, "latin1")
    ("_codecs", "encode"),
    # protocol-5 pickles rebuild arrays with numpy's _frombuffer(bytes, dtype, shape, order)
    ("numpy.core.numeric", "_frombuffer"),
    ("numpy._core.numeric", "_frombuffer"),
    ("builtins", "set"),
    ("builtins", "frozenset"),
    ("builtins", "complex"),
    ("builtins", "bytearray"),
    ("collections", "OrderedDict"),
})

VERTEX_KEYS = ("vertices", "verts", "vertex", "trajectory", "traj", "points")
FACE_KEYS = ("faces", "face", "triangles", "tris")
CAPTION_KEYS = ("caption", "text", "prompt", "description")
NAME_KEYS = ("name", "clip", "id", "uid")


class UnsafePickleError(ReadError):
    pass


class RestrictedUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str):
        if (module, name) not in ALLOWED_GLOBALS:
            raise UnsafePickleError(f"pickle references {module}.{name}, which is not a plain "
                                    "container or numpy array: refused, nothing was executed")
        return super().find_class(module, name)


def restricted_loads(data: bytes):
    try:
        return RestrictedUnpickler(io.BytesIO(data)).load()
    except UnsafePickleError:
        raise
    except Exception as e:
        raise ReadError(f"not a readable pickle ({type(e).__name__}: {e})") from e


def _pick(record: dict, keys: tuple[str, ...]):
    for k in keys:
        if k in record:
            return record[k]
    return None


def _to_mesh(record, path: Path, clip: str, fps: float, max_frames) -> AnimatedMesh:
    if not isinstance(record, dict):
        raise ReadError(f"record {clip or 0} is a {type(record).__name__}, expected a dict")
    v, f = _pick(record, VERTEX_KEYS), _pick(record, FACE_KEYS)
    if v is None or f is None:
        raise ReadError(f"record {clip or 0} lacks vertices/faces (keys: {sorted(map(str, record))})")
    vertices, faces = mesh_arrays(v, f, max_frames, f"record {clip or 0}: ")
    caption = _pick(record, CAPTION_KEYS)
    name = _pick(record, NAME_KEYS)
    return AnimatedMesh(vertices, faces, float(record.get("fps", fps)),
                        str(name) if name is not None and not clip else clip, str(path),
                        str(record.get("licence", record.get("license", ""))),
                        str(caption) if caption is not None else "")


def read_dymesh_bin(path: str | Path, fps: float = 30.0, max_frames: int | None = None,
                    **_ignored) -> list[AnimatedMesh]:
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise ReadError(f"cannot read file: {e}") from e
    obj = restricted_loads(data)
    if isinstance(obj, dict) and _pick(obj, VERTEX_KEYS) is None and obj and \
            all(isinstance(v, dict) for v in obj.values()):
        items = [(str(k), v) for k, v in obj.items()]  # {name: record}
    elif isinstance(obj, (list, tuple)):
        items = [(f"{i:04d}", v) for i, v in enumerate(obj)]
    else:
        items = [("", obj)]
    return [_to_mesh(rec, path, clip, fps, max_frames) for clip, rec in items]
