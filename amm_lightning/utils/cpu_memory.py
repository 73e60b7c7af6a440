"""Process heap setting for CPU training on Linux (glibc).

PyTorch's CPU tensors come from malloc. glibc serves blocks below its mmap threshold from
the heap and raises that threshold (up to 32 MB) each time a large mapped block is
freed, so after a few steps most activations live in a heap that freed tensors fragment
and that never shrinks: at 8,192 vertices the paper-size VAE peaks at ~1.7 GB RSS for
~1.2 GB of live tensors. A fixed threshold maps the large blocks and returns them on
free (8 MB: 1.41 GB peak for ~8% step time, the page faults of fresh mappings)."""

from __future__ import annotations

import ctypes
import ctypes.util
import logging

log = logging.getLogger(__name__)

M_MMAP_THRESHOLD = -3  # glibc <malloc.h>


def set_mmap_threshold(megabytes: float | None) -> bool:
    """Fix glibc's mmap threshold to ``megabytes`` (None: leave malloc alone).
    Returns True when applied; False (with a log line) where malloc is not glibc's."""
    if megabytes is None:
        return False
    size = int(float(megabytes) * (1 << 20))
    if not 0 < size <= 1 << 25:  # glibc caps the threshold at 32 MB on 64-bit
        raise ValueError(f"mmap threshold must be in (0, 32] MB, got {megabytes}")
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        log.info("mmap threshold not set: no glibc mallopt in this process")
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return bool(mallopt(M_MMAP_THRESHOLD, size))
