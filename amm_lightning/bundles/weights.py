"""The weights side of bundle loading: safetensors files checked without trusting them, a
header compared with a network's state_dict, and a budget that stops building a network far
larger than its weights."""

from __future__ import annotations

import contextlib
import json
import math
from pathlib import Path
from typing import Iterator

import torch

from amm_lightning.bundles.errors import BundleError
from amm_lightning.bundles.jsonio import reject_constant

MAX_SAFETENSORS_HEADER = 64 << 20
# dtypes a safetensors header may name -> bytes per element
_ST_DTYPE_BYTES = {"BOOL": 1, "U8": 1, "I8": 1, "F8_E5M2": 1, "F8_E4M3": 1, "I16": 2, "U16": 2,
                   "F16": 2, "BF16": 2, "I32": 4, "U32": 4, "F32": 4, "I64": 8, "U64": 8, "F64": 8}


def check_safetensors_file(path: Path) -> dict[str, dict]:
    """Validate a safetensors file's framing without trusting it: 8-byte little-endian header
    length within the file, a JSON object header, every tensor's byte range inside the data
    and consistent with its dtype and shape. -> the header's tensor entries."""
    path = Path(path)
    if not path.is_file():
        raise BundleError(f"{path}: weights file not found")
    size = path.stat().st_size
    if size < 8:
        raise BundleError(f"{path}: not a safetensors file ({size} bytes, truncated or empty)")
    with open(path, "rb") as f:
        n = int.from_bytes(f.read(8), "little")
        if n < 2 or n > size - 8 or n > MAX_SAFETENSORS_HEADER:
            raise BundleError(f"{path}: not a safetensors file (header claims {n} bytes, file has "
                              f"{size}; a pickle or zip checkpoint is refused, export it with amm-export)")
        raw = f.read(n)
    try:
        header = json.loads(raw.decode("utf-8"), parse_constant=reject_constant)
    except (UnicodeDecodeError, ValueError, RecursionError):
        raise BundleError(f"{path}: not a safetensors file (header is not JSON)") from None
    if not isinstance(header, dict):
        raise BundleError(f"{path}: not a safetensors file (header is not a JSON object)")
    data_len = size - 8 - n
    entries = {}
    for name, info in header.items():
        if name == "__metadata__":
            continue
        if not (isinstance(info, dict) and isinstance(info.get("dtype"), str)
                and isinstance(info.get("shape"), list) and isinstance(info.get("data_offsets"), list)):
            raise BundleError(f"{path}: malformed safetensors entry {name!r:.80}")
        shape, offs = info["shape"], info["data_offsets"]
        if info["dtype"] not in _ST_DTYPE_BYTES:
            raise BundleError(f"{path}: tensor {name!r:.80} has unknown dtype {info['dtype']!r:.20}")
        if not all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape) \
                or len(offs) != 2 or not all(isinstance(o, int) and not isinstance(o, bool) for o in offs):
            raise BundleError(f"{path}: tensor {name!r:.80} has a malformed shape or offsets")
        begin, end = offs
        nbytes = math.prod(shape) * _ST_DTYPE_BYTES[info["dtype"]]
        if not (0 <= begin <= end <= data_len) or end - begin != nbytes:
            raise BundleError(f"{path}: tensor {name!r:.80} claims bytes [{begin}, {end}) for "
                              f"{nbytes} bytes of data but the file holds {data_len} (truncated?)")
        entries[name] = info
    return entries


def read_safetensors(path: Path, device: str = "cpu") -> dict[str, torch.Tensor]:
    """Checked safetensors read; never falls back to torch.load."""
    from safetensors.torch import load_file

    check_safetensors_file(path)
    try:
        return load_file(str(path), device=device)
    except Exception as e:
        raise BundleError(f"{path}: cannot read safetensors ({type(e).__name__}: {e})") from None


_ST_FLOAT_DTYPES = {"F16", "BF16", "F32", "F64", "F8_E5M2", "F8_E4M3"}


def check_header_fits(header: dict[str, dict], own: dict[str, torch.Tensor], path: Path, net_name: str) -> None:
    """A checked safetensors header against a state_dict (real or meta tensors): the same
    names, the same shapes, floating-point where the network is."""
    missing = sorted(set(own) - set(header))
    unexpected = sorted(set(header) - set(own))
    if missing or unexpected:
        raise BundleError(f"{path}: weights do not match {net_name} "
                          f"({len(missing)} missing e.g. {missing[:3]}, "
                          f"{len(unexpected)} unexpected e.g. {unexpected[:3]})")
    for k, info in header.items():
        if tuple(info["shape"]) != tuple(own[k].shape):
            raise BundleError(f"{path}: tensor {k!r} has shape {tuple(info['shape'])}, "
                              f"{net_name} expects {tuple(own[k].shape)}")
        if (info["dtype"] in _ST_FLOAT_DTYPES) != own[k].is_floating_point():
            raise BundleError(f"{path}: tensor {k!r} is {info['dtype']}, expected {own[k].dtype}")


def load_weights_into(net: torch.nn.Module, path: Path, device: str = "cpu") -> None:
    """Names, shapes and dtypes must match the built network exactly; they are compared from
    the checked header before any tensor data is read."""
    check_header_fits(check_safetensors_file(path), net.state_dict(), path, type(net).__name__)
    net.load_state_dict(read_safetensors(path, device), strict=True)


@contextlib.contextmanager
def construction_budget(header: dict[str, dict], where: str, name: str) -> Iterator[None]:
    """Stop a construction that registers far more tensors or elements than the weights hold
    (twice as many, plus slack for helpers built and dropped): a huge depth costs a few blocks."""
    from torch.nn.modules import module as nn_module

    max_tensors = 2 * len(header) + 64
    max_elements = 2 * sum(math.prod(info["shape"]) for info in header.values()) + (1 << 20)
    seen = [0, 0]

    def count(_module, _name, tensor):
        if tensor is None:
            return
        seen[0] += 1
        seen[1] += tensor.numel()
        if seen[0] > max_tensors or seen[1] > max_elements:
            raise BundleError(f"{where}: {name} with these kwargs is larger than its weights file "
                              f"({len(header)} tensors, {max_elements // 2 - (1 << 19)} values): "
                              "the config does not match the weights")

    handles = [nn_module.register_module_parameter_registration_hook(count),
               nn_module.register_module_buffer_registration_hook(count)]
    try:
        yield
    finally:
        for h in handles:
            h.remove()
