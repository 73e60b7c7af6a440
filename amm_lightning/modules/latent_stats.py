"""Per-channel latent statistics for SGTT normalisation.

Streaming mean / variance in float64 with the parallel algorithm of Chan et al.
(count, mean, M2 per channel). Partial results of different batches, shards or ranks are
combined with ``merge``; under DDP, ``all_gather_merge`` gathers every rank's
(count, mean, M2) and merges them. Means are never summed across ranks: the ranks see
different numbers of tokens, and summing (or averaging) per-rank means and variances
is wrong (the conference code all-reduces them as sums, which is wrong under DDP).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import torch

from amm_lightning.utils.distributed import all_gather_tensors


@dataclass
class RunningStats:
    """count (scalar), mean (C,), m2 (C,) in float64. m2 = sum of squared deviations."""

    count: torch.Tensor
    mean: torch.Tensor
    m2: torch.Tensor

    @classmethod
    def empty(cls, channels: int, device: torch.device | str = "cpu") -> "RunningStats":
        z = torch.zeros(channels, dtype=torch.float64, device=device)
        return cls(torch.zeros((), dtype=torch.float64, device=device), z, z.clone())

    @classmethod
    def from_samples(cls, x: torch.Tensor) -> "RunningStats":
        """x (K, C): K samples of C channels."""
        x = x.detach().reshape(-1, x.shape[-1]).double()
        n = x.shape[0]
        if n == 0:
            return cls.empty(x.shape[-1], x.device)
        mean = x.mean(dim=0)
        m2 = ((x - mean) ** 2).sum(dim=0)
        return cls(torch.tensor(float(n), dtype=torch.float64, device=x.device), mean, m2)

    def update(self, x: torch.Tensor) -> "RunningStats":
        """Add samples x (..., C) in place (one merge with the batch's exact stats)."""
        merged = merge(self, RunningStats.from_samples(x.to(self.mean.device)))
        self.count, self.mean, self.m2 = merged.count, merged.mean, merged.m2
        return self

    @property
    def var(self) -> torch.Tensor:
        """Population variance (ddof = 0); zeros while empty."""
        return self.m2 / self.count.clamp(min=1.0)

    @property
    def std(self) -> torch.Tensor:
        return self.var.sqrt()

    def pack(self) -> torch.Tensor:
        """(1 + 2C,) float64: [count, mean..., m2...] (one tensor for collectives)."""
        return torch.cat([self.count.reshape(1), self.mean, self.m2])

    @classmethod
    def unpack(cls, packed: torch.Tensor) -> "RunningStats":
        c = (packed.numel() - 1) // 2
        return cls(packed[0].clone(), packed[1 : 1 + c].clone(), packed[1 + c :].clone())

    def to_dict(self) -> dict:
        return {
            "count": int(round(float(self.count))),
            "mean": self.mean.cpu().tolist(),
            "std": self.std.cpu().tolist(),
        }


def merge(a: RunningStats, b: RunningStats) -> RunningStats:
    """Chan et al.: combine two partial results exactly (order does not matter)."""
    n = a.count + b.count
    if float(n) == 0.0:
        return RunningStats(n.clone(), a.mean.clone(), a.m2.clone())
    delta = b.mean - a.mean
    mean = a.mean + delta * (b.count / n)
    m2 = a.m2 + b.m2 + delta**2 * (a.count * b.count / n)
    return RunningStats(n, mean, m2)


def all_gather_merge(stats: RunningStats, group=None) -> RunningStats:
    """Merge the stats of every rank (identical result on all ranks). No-op without an
    initialised process group. The backend must handle float64 (gloo and NCCL do)."""
    gathered = all_gather_tensors(stats.pack(), group)
    if len(gathered) == 1:
        return stats
    out = RunningStats.unpack(gathered[0])
    for g in gathered[1:]:  # fixed rank order: every rank computes the same floats
        out = merge(out, RunningStats.unpack(g))
    return out


def write_latent_stats(stats: dict[str, RunningStats], dirpath: str | Path, extra: dict | None = None,
                       filename: str = "latent_stats") -> tuple[Path, Path]:
    """Write ``<filename>.json`` (readable, float lists) and ``<filename>.safetensors``
    (``<name>.mean``, ``<name>.std`` float64 (C,), ``<name>.count``) into dirpath."""
    from safetensors.torch import save_file

    dirpath = Path(dirpath)
    dirpath.mkdir(parents=True, exist_ok=True)
    doc = {name: s.to_dict() for name, s in stats.items()}
    if extra:
        doc["meta"] = extra
    json_path = dirpath / f"{filename}.json"
    json_path.write_text(json.dumps(doc, indent=2))
    tensors = {}
    for name, s in stats.items():
        tensors[f"{name}.mean"] = s.mean.detach().cpu().contiguous()
        tensors[f"{name}.std"] = s.std.detach().cpu().contiguous()
        tensors[f"{name}.count"] = s.count.detach().cpu().reshape(1).contiguous()
    st_path = dirpath / f"{filename}.safetensors"
    save_file(tensors, str(st_path))
    return json_path, st_path


def read_latent_stats(path: str | Path) -> dict[str, dict]:
    """Read the JSON written by write_latent_stats -> {name: {count, mean, std}}."""
    return json.loads(Path(path).read_text())



# ----------------------------------------------------------- the generator's own statistics

SGTT_STATS_NAMES = ("vertex", "traj", "traj_mu")


class SGTTStatsAccumulator:
    """Statistics of what the SGTT models, over its own training latents in its own
    coordinates: "vertex" (V0^n), "traj_mu" (posterior means) and "traj" (posterior samples
    Z = mu + sigma eps, exactly: mean(mu), var(mu) + mean(sigma^2); no sampling noise)."""

    def __init__(self):
        self.stats: dict[str, RunningStats] = {}

    def update(self, lat: dict) -> "SGTTStatsAccumulator":
        """lat: shape_latent (B, n, D), mu / logvar (B, C, n, D), token_mask, chunk_mask."""
        tm, cm = lat["token_mask"].bool(), lat["chunk_mask"].bool()
        real = cm[:, :, None] & tm[:, None, :]
        parts = {"vertex": lat["shape_latent"][tm], "traj_mu": lat["mu"][real],
                 "sigma2": lat["logvar"][real].double().exp()}
        for name, x in parts.items():
            if name not in self.stats:
                self.stats[name] = RunningStats.empty(x.shape[-1], x.device)
            self.stats[name].update(x)
        return self

    def result(self, width: int, merge_ranks: bool = True, device="cpu") -> dict[str, RunningStats]:
        """{"vertex", "traj", "traj_mu"}; merged over DDP ranks (call on every rank: a rank
        that saw nothing joins with empty statistics of ``width`` channels)."""
        for name in ("vertex", "traj_mu", "sigma2"):
            self.stats.setdefault(name, RunningStats.empty(width, device))
        stats = {k: (all_gather_merge(v) if merge_ranks else v) for k, v in self.stats.items()}
        if float(stats["traj_mu"].count) == 0 or float(stats["vertex"].count) == 0:
            raise ValueError("no latents seen: cannot compute the SGTT's latent statistics")
        mu, s2 = stats["traj_mu"], stats["sigma2"]
        traj = RunningStats(mu.count.clone(), mu.mean.clone(), mu.m2 + s2.mean * s2.count)
        return {"vertex": stats["vertex"], "traj": traj, "traj_mu": mu}


def stats_to_plain(stats: dict[str, RunningStats]) -> dict[str, dict]:
    """{name: {count, mean, std}} with float lists (checkpoint- and JSON-safe)."""
    return {name: s.to_dict() for name, s in stats.items()}


def plain_to_tensors(plain: dict) -> dict[str, dict[str, torch.Tensor]]:
    """{name: {mean, std}} lists -> float32 tensors, checked (positive, finite std)."""
    out = {}
    for name, entry in plain.items():
        if not (isinstance(entry, dict) and "mean" in entry and "std" in entry):
            continue
        mean = torch.tensor(entry["mean"], dtype=torch.float32)
        std = torch.tensor(entry["std"], dtype=torch.float32)
        if not (torch.isfinite(std).all() and (std > 0).all() and torch.isfinite(mean).all()):
            raise ValueError(f"latent statistics {name!r}: non-finite mean or non-positive std")
        out[name] = {"mean": mean, "std": std}
    return out


def select_modelled(stats: dict, latent_sample: str | None) -> dict:
    """{"vertex", "traj"} for animate(): "traj" = the statistics of what the SGTT models."""
    key = "traj_mu" if latent_sample == "mean" and "traj_mu" in stats else "traj"
    return {"vertex": stats["vertex"], "traj": stats[key]}
