"""Helpers shared by the bench scripts (importable because a script's own folder is on sys.path)."""

from __future__ import annotations

import json
import time
from pathlib import Path

import torch


def parse_fields(items: list[str], flag: str) -> dict:
    """["FIELD=VALUE", ...] -> {FIELD: VALUE}: a JSON value (false, 256, 0.5), else the bare
    string (plta_impl=sparse). A malformed item exits with a one-line error naming ``flag``."""
    out = {}
    for kv in items:
        key, sep, value = kv.partition("=")
        if not sep or not key:
            raise SystemExit(f"{flag} {kv!r}: expected FIELD=VALUE")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def peak_rss_mb() -> float:
    """Peak resident memory of this process in MB (VmHWM; ru_maxrss where /proc is absent)."""
    status = Path("/proc/self/status")
    if status.exists():
        for line in status.read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def gemm_gflops(reps: int = 10, dtype: torch.dtype = torch.float32) -> float:
    """Calibration printed next to timings: the 2048^3 GEMM rate at the current thread count, fp32
    unless told (the VM's CPUs may be shared, so figures are only comparable at similar rates)."""
    a, b = torch.randn(2048, 2048, dtype=dtype), torch.randn(2048, 2048, dtype=dtype)
    a @ b
    t0 = time.perf_counter()
    for _ in range(reps):
        a @ b
    return reps * 2 * 2048 ** 3 / (time.perf_counter() - t0) / 1e9
