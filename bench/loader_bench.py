"""Loader benchmark: throughput (samples/s, MB/s of shard bytes) with 0/1/2 workers and
the padded-slot fraction of bucketed batches against one global pad to 4096 vertices.

    python bench/loader_bench.py                         # generated 4096v/16f shards + demo data
    python bench/loader_bench.py --shards ROOT           # also an existing shard root (real-derived)
    python bench/loader_bench.py --workers 0 1 2 --batches 40 --no-demo

The demo data (real sample meshes + data_prep.synthetic clips) are built with data_prep into
a temporary folder unless --no-demo; --real points at the raw meshes.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import webdataset as wds

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from amm_lightning.data.bucketing import vertex_bucket  # noqa: E402
from amm_lightning.data.datamodule import MeshDataModule  # noqa: E402
from amm_lightning.data.sources import resolve_shards  # noqa: E402
from data_prep import schema  # noqa: E402

BUCKETS = (64, 128, 256, 512, 768, 1024, 1536, 2048, 3072, 4096, 6144, 8192)


def write_grid_shards(root: Path, num_samples: int, side: int, frames: int, per_shard: int = 64) -> str:
    """num_samples waving side x side grids (side^2 vertices), frames frames each."""
    subset = schema.subset_name(4096, frames, "train")
    folder = root / subset
    folder.mkdir(parents=True, exist_ok=True)
    u, v = np.meshgrid(np.linspace(-0.4, 0.4, side), np.linspace(-0.4, 0.4, side), indexing="ij")
    v0 = np.stack([u.ravel(), v.ravel(), np.zeros(side * side)], 1).astype(np.float32)
    idx = np.arange(side * side).reshape(side, side)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([b, d, c], 1)])
    t = np.arange(frames, dtype=np.float32)[:, None]
    with wds.ShardWriter(str(folder / schema.shard_pattern(subset)), maxcount=per_shard, verbose=0) as sink:
        for i in range(num_samples):
            verts = np.repeat(v0[None], frames, 0)
            verts[..., 2] = 0.05 * np.sin(0.3 * t + 6 * v0[None, :, 0] + i)
            key = f"grid{i:06d}"
            meta = {"source": key, "source_id": key, "clip": "", "start": 0, "reversed": False,
                    "fps": 24, "T": frames, "N": side * side, "M": len(faces),
                    "num_chunks": schema.num_chunks(frames), "caption": "a waving grid",
                    "center": [0.0, 0.0, 0.0], "scale": 1.0, "licence": "", "synthetic": True,
                    "split": "train", "subset": subset}
            sink.write(schema.encode_sample(key, verts, faces, meta))
    return str(folder / "*.tar")


def shard_bytes_per_sample(urls: list[str]) -> float:
    total = sum(os.path.getsize(u) for u in urls)
    count = sum(1 for _ in wds.WebDataset(urls, shardshuffle=False, empty_check=False)) or 1
    return total / count


def throughput(spec, data_dir, frames, workers, batches, batch_size=16, topology_cache=64):
    dm = MeshDataModule(stages=[dict(train=spec, frames=frames, steps=batches + 1, batch_size=batch_size)],
                        data_dir=data_dir, vertex_buckets=BUCKETS, num_workers=workers,
                        shuffle_buffer=16, epoch_steps=batches + 1, topology_cache=topology_cache)
    loader = dm.loader(dm.train_stream(0), workers)
    it = iter(loader)
    next(it)  # worker start-up and the first shard open are not steady state
    t0, n = time.perf_counter(), 0
    for batch in it:
        n += batch["vertices"].shape[0]
    return n / (time.perf_counter() - t0)


def padding_stats(spec, data_dir, frames, batch_size=None, max_tokens=None, batches=200):
    """Padded-slot fraction of bucketed training batches, per (chunks, bucket), vs a
    global pad of every sample to 4096 vertices."""
    dm = MeshDataModule(stages=[dict(train=spec, frames=frames, steps=batches, batch_size=batch_size,
                                     max_tokens=max_tokens)],
                        data_dir=data_dir, vertex_buckets=BUCKETS, num_workers=0, shuffle_buffer=32,
                        epoch_steps=batches)
    real, total = defaultdict(int), defaultdict(int)
    global_real = global_total = 0
    for batch in dm.loader(dm.train_stream(0), 0):
        n = batch["num_vertices"]
        B, T, N, _ = batch["vertices"].shape
        key = (T // 16, vertex_bucket(int(n.max()), BUCKETS))
        real[key] += int(n.sum())
        total[key] += B * N
        small = n[n <= 4096]
        global_real += int(small.sum())
        global_total += 4096 * len(small)
    per_bucket = {k: 1 - real[k] / total[k] for k in sorted(real)}
    overall = 1 - sum(real.values()) / max(sum(total.values()), 1)
    global_pad = 1 - global_real / max(global_total, 1)
    return overall, global_pad, per_bucket, sum(real.values()), sum(total.values())


def build_demo(out: Path, real: Path | None, clips: int) -> Path:
    from data_prep.pipeline import prepare
    from data_prep.synthetic import synthetic_sources

    inputs = [str(real)] if real is not None and real.is_dir() else []
    prepare(inputs, out, sources=synthetic_sources(clips, seed=0), windows=(16, 32, 64),
            subset_max_vertices=(4096, 8192))
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--workers", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--batches", type=int, default=30, help="timed batches of 16 per run")
    p.add_argument("--samples", type=int, default=256, help="generated 4096v/16f samples")
    p.add_argument("--shards", type=Path, default=None, help="existing shard root to benchmark too")
    p.add_argument("--real", type=Path, default=REPO.parent / "shared" / "data" / "real")
    p.add_argument("--clips", type=int, default=120, help="synthetic clips in the demo data")
    p.add_argument("--no-demo", action="store_true")
    p.add_argument("--buckets", type=int, nargs="+", default=None,
                   help="vertex bucket edges (default: sqrt(2) steps 64..8192)")
    p.add_argument("--no-padding", action="store_true", help="skip the padded-slot runs")
    p.add_argument("--max-tokens", type=int, default=65536, help="token budget for the padding run")
    args = p.parse_args()
    global BUCKETS
    if args.buckets:
        BUCKETS = tuple(sorted(args.buckets))
    print(f"vertex buckets: {BUCKETS}")

    tmp = Path(tempfile.mkdtemp(prefix="loader_bench_"))
    print(f"cpu cores: {os.cpu_count()}, scratch: {tmp}")
    grid_spec = write_grid_shards(tmp / "grid", args.samples, 64, 16)
    sets = [("generated 4096v/16f", grid_spec, None, 16)]
    roots = []
    if args.shards is not None:
        roots.append(("given", args.shards))
    if not args.no_demo:
        t0 = time.perf_counter()
        roots.append(("demo (real+synthetic)", build_demo(tmp / "demo", args.real, args.clips)))
        print(f"built demo shards in {time.perf_counter() - t0:.1f} s")
    for name, root in roots:
        for sub in ("DM_4096v_16f_train", "DM_8192v_16f_train"):
            if (Path(root) / sub).is_dir():
                sets.append((f"{name} {sub}", sub, str(root), 16))

    print("\n== throughput (training stream, batch 16, bucketed, with normals + 1-ring) ==")
    print("(topology cache 0 = every sample recomputes its 1-ring graph: the cold case)")
    print(f"{'shards':42s} {'cache':>5s} {'workers':>7s} {'samples/s':>10s} {'per worker':>10s} {'MB/s':>8s}")
    for name, spec, root, frames in sets:
        per_sample = shard_bytes_per_sample(resolve_shards(spec, root))
        for cache in (64, 0):
            for w in args.workers:
                rate = throughput(spec, root, frames, w, args.batches, topology_cache=cache)
                print(f"{name:42s} {cache:5d} {w:7d} {rate:10.1f} {rate / max(w, 1):10.1f} "
                      f"{rate * per_sample / 2**20:8.1f}", flush=True)

    if args.no_padding:
        return
    print("\n== padded-slot fraction (padding / vertex slots) ==")
    for name, root in roots:
        for frames in (16, 32, 64):
            for maxv in (4096, 8192):
                sub = f"DM_{maxv}v_{frames}f_train"
                if not (Path(root) / sub).is_dir():
                    continue
                for label, kw in (("batch 16", dict(batch_size=16)),
                                  (f"max_tokens {args.max_tokens}", dict(max_tokens=args.max_tokens))):
                    overall, glob_pad, per_bucket, real, total = padding_stats(sub, str(root), frames, **kw)
                    buckets = ", ".join(f"{c}c/<={BUCKETS[b] if b < len(BUCKETS) else 'inf'}: {f:.1%}"
                                        for (c, b), f in per_bucket.items())
                    print(f"{name} {sub} [{label}]: bucketed {overall:.1%}  vs global pad to 4096 "
                          f"{glob_pad:.1%}   per (chunks, bucket): {buckets}")


if __name__ == "__main__":
    main()
