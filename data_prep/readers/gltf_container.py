"""glTF 2.0 container: the JSON document and its buffers (.gltf with embedded or external
buffers, .glb), and accessor decoding, with bounds checks so that a truncated or lying file
gives a clear ReadError. The GLB framing constants are also what amm_lightning/io/glb_writer.py
writes."""

from __future__ import annotations

import base64
import json
import struct
from pathlib import Path
from urllib.parse import unquote

import numpy as np

from data_prep.types import ReadError

GLB_MAGIC = 0x46546C67  # b"glTF"
CHUNK_JSON = 0x4E4F534A
CHUNK_BIN = 0x004E4942

COMPONENT_DTYPES = {
    5120: np.dtype("<i1"),
    5121: np.dtype("<u1"),
    5122: np.dtype("<i2"),
    5123: np.dtype("<u2"),
    5125: np.dtype("<u4"),
    5126: np.dtype("<f4"),
}
NUM_COMPONENTS = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}

MODE_TRIANGLES, MODE_TRIANGLE_STRIP, MODE_TRIANGLE_FAN = 4, 5, 6
UNSUPPORTED_EXTENSIONS = ("KHR_draco_mesh_compression", "EXT_meshopt_compression",
                          "KHR_meshopt_compression")



class GltfFile:
    """Parsed JSON document plus its binary buffers, with accessor decoding."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        try:
            data = self.path.read_bytes()
        except OSError as e:
            raise ReadError(f"cannot read file: {e}") from e
        if data[:4] == b"glTF":
            self.doc, bin_chunk = parse_glb(data)
        else:
            try:
                self.doc = json.loads(data.decode("utf-8"))
            except (UnicodeDecodeError, json.JSONDecodeError) as e:
                raise ReadError(f"not a glTF file: JSON does not parse ({e})") from e
            bin_chunk = None
        if not isinstance(self.doc, dict) or "asset" not in self.doc:
            raise ReadError("not a glTF file: no 'asset' object")
        version = str(self.doc["asset"].get("version", ""))
        if not version.startswith("2"):
            raise ReadError(f"unsupported glTF version {version!r} (need 2.x)")
        required = set(self.doc.get("extensionsRequired", []))
        bad = sorted(required.intersection(UNSUPPORTED_EXTENSIONS))
        if bad:
            raise ReadError(f"unsupported required extension(s): {', '.join(bad)}")
        self.buffers = [self._load_buffer(i, b, bin_chunk)
                        for i, b in enumerate(self.doc.get("buffers", []))]
        self._accessor_cache: dict[tuple[int, bool], np.ndarray] = {}

    def _load_buffer(self, index: int, buf: dict, bin_chunk: bytes | None) -> bytes:
        length = int(buf.get("byteLength", 0))
        uri = buf.get("uri")
        if uri is None:
            if bin_chunk is None:
                raise ReadError(f"buffer {index} has no uri and the file has no BIN chunk")
            data = bin_chunk
        elif uri.startswith("data:"):
            try:
                data = base64.b64decode(uri.split(",", 1)[1], validate=False)
            except (IndexError, ValueError) as e:
                raise ReadError(f"buffer {index}: bad data URI ({e})") from e
        else:
            file = self.path.parent / unquote(uri)
            try:
                data = file.read_bytes()
            except OSError as e:
                raise ReadError(f"buffer {index}: cannot read external file {uri!r} ({e})") from e
        if len(data) < length:
            raise ReadError(f"buffer {index} is truncated: byteLength {length}, "
                            f"only {len(data)} bytes present")
        return data

    def accessor(self, index: int, normalize: bool = True) -> np.ndarray:
        """Accessor `index` as an array (count, components); float64 for float or
        normalised data, int64 for integer data."""
        key = (int(index), normalize)
        if key not in self._accessor_cache:
            self._accessor_cache[key] = self._read_accessor(int(index), normalize)
        return self._accessor_cache[key]

    def _read_accessor(self, index: int, normalize: bool) -> np.ndarray:
        accessors = self.doc.get("accessors", [])
        if not 0 <= index < len(accessors):
            raise ReadError(f"accessor {index} does not exist")
        acc = accessors[index]
        dtype = COMPONENT_DTYPES.get(acc.get("componentType"))
        ncomp = NUM_COMPONENTS.get(acc.get("type"))
        if dtype is None or ncomp is None:
            raise ReadError(f"accessor {index}: bad componentType/type "
                            f"{acc.get('componentType')}/{acc.get('type')}")
        count = int(acc.get("count", 0))
        if count < 0:
            raise ReadError(f"accessor {index}: negative count")
        if "bufferView" in acc:
            raw = self._strided(self._buffer_view(acc["bufferView"]), int(acc.get("byteOffset", 0)),
                                count, ncomp, dtype, f"accessor {index}")
            out = raw.copy()
        else:  # no buffer view: all zeros (usually with a sparse substitution)
            out = np.zeros((count, ncomp), dtype)
        sparse = acc.get("sparse")
        if sparse:
            n = int(sparse.get("count", 0))
            idx_info, val_info = sparse["indices"], sparse["values"]
            idx_dtype = COMPONENT_DTYPES.get(idx_info.get("componentType"))
            if idx_dtype is None:
                raise ReadError(f"accessor {index}: bad sparse index type")
            idx = self._strided(self._buffer_view(idx_info["bufferView"]),
                                int(idx_info.get("byteOffset", 0)), n, 1, idx_dtype,
                                f"accessor {index} sparse indices")[:, 0].astype(np.int64)
            vals = self._strided(self._buffer_view(val_info["bufferView"]),
                                 int(val_info.get("byteOffset", 0)), n, ncomp, dtype,
                                 f"accessor {index} sparse values")
            if n and (idx.min() < 0 or idx.max() >= count):
                raise ReadError(f"accessor {index}: sparse index out of range")
            out[idx] = vals
        if dtype.kind == "f":
            return out.astype(np.float64)
        if normalize and acc.get("normalized", False):
            # glTF normalised integers: unsigned c / max, signed max(c / max, -1)
            info = np.iinfo(dtype)
            scaled = out.astype(np.float64) / info.max
            return np.maximum(scaled, -1.0) if info.min < 0 else scaled
        return out.astype(np.int64)

    def _buffer_view(self, index: int) -> tuple[bytes, int, int, int | None]:
        views = self.doc.get("bufferViews", [])
        if not 0 <= int(index) < len(views):
            raise ReadError(f"bufferView {index} does not exist")
        view = views[int(index)]
        b = int(view.get("buffer", -1))
        if not 0 <= b < len(self.buffers):
            raise ReadError(f"bufferView {index}: buffer {b} does not exist")
        offset, length = int(view.get("byteOffset", 0)), int(view.get("byteLength", 0))
        if offset < 0 or length < 0 or offset + length > len(self.buffers[b]):
            raise ReadError(f"bufferView {index} runs past the end of buffer {b} "
                            f"({offset}+{length} > {len(self.buffers[b])} bytes; truncated file?)")
        return self.buffers[b], offset, length, view.get("byteStride")

    @staticmethod
    def _strided(view, offset, count, ncomp, dtype, what) -> np.ndarray:
        buffer, view_offset, view_length, stride = view
        elem = ncomp * dtype.itemsize
        stride = int(stride) if stride else elem
        if count == 0:
            return np.zeros((0, ncomp), dtype)
        if offset < 0 or offset + stride * (count - 1) + elem > view_length:
            raise ReadError(f"{what} runs past the end of its bufferView (truncated file?)")
        return np.ndarray((count, ncomp), dtype, buffer=buffer, offset=view_offset + offset,
                          strides=(stride, dtype.itemsize))


def parse_glb(data: bytes) -> tuple[dict, bytes | None]:
    if len(data) < 20:
        raise ReadError(f"truncated GLB: {len(data)} bytes, shorter than a GLB header")
    magic, version, length = struct.unpack_from("<III", data, 0)
    if magic != GLB_MAGIC:
        raise ReadError("not a GLB file (bad magic)")
    if version != 2:
        raise ReadError(f"unsupported GLB container version {version}")
    if length > len(data):
        raise ReadError(f"truncated GLB: header says {length} bytes, file has {len(data)}")
    doc, bin_chunk, pos = None, None, 12
    while pos + 8 <= length:
        chunk_len, chunk_type = struct.unpack_from("<II", data, pos)
        pos += 8
        if pos + chunk_len > length:
            raise ReadError(f"truncated GLB: chunk of {chunk_len} bytes at offset {pos - 8} "
                            f"runs past the end ({length} bytes)")
        chunk = data[pos:pos + chunk_len]
        pos += chunk_len
        if chunk_type == CHUNK_JSON and doc is None:
            try:
                doc = json.loads(chunk.decode("utf-8"))
            except (UnicodeDecodeError, json.JSONDecodeError) as e:
                raise ReadError(f"GLB JSON chunk does not parse ({e})") from e
        elif chunk_type == CHUNK_BIN and bin_chunk is None:
            bin_chunk = chunk
    if doc is None:
        raise ReadError("GLB has no JSON chunk")
    return doc, bin_chunk
