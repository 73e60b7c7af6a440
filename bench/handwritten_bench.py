"""The two hand-written parts next to the library that could replace them (issue 22):

1. GLB container: io/glb_writer.pack_glb / unpack_glb vs pygltflib (a core dependency) for
   the same document and BIN chunk: time and peak extra memory to pack, and whether
   pygltflib's bytes load back.
2. EMA: modules/ema.EMA.update (fp32 shadow, one torch._foreach_lerp_) vs Lightning 2.6's
   EMAWeightAveraging machinery (torch.optim.swa_utils.AveragedModel over the whole
   LightningModule with get_ema_avg_fn, one call per tensor; and with the foreach
   get_ema_multi_avg_fn that WeightAveraging also accepts): time per update and the memory
   of the copy it keeps.

    python bench/handwritten_bench.py [--vertices 50176 --frames 64] [--ema-preset paper]
"""
from __future__ import annotations

import argparse
import json
import time
import tracemalloc

import numpy as np
import torch

from bench_utils import peak_rss_mb


def _best(fn, reps: int) -> float:
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def glb_case(n: int, frames: int, reps: int) -> dict:
    import pygltflib

    from amm_lightning.io.glb_writer import build_glb, pack_glb, unpack_glb

    rng = np.random.default_rng(0)
    verts = rng.normal(size=(frames, n, 3)).astype(np.float32)
    faces = rng.integers(0, n, size=(2 * n, 3))
    data = build_glb(verts, faces, normals=False)
    doc, b = unpack_glb(data)
    doc_json = json.dumps({k: v for k, v in doc.items() if k not in ("buffers", "bufferViews", "accessors")})

    def ours():
        d = json.loads(doc_json)
        return pack_glb(d, _copy_bin(b))

    def _pyg():
        g = pygltflib.GLTF2.from_json(json.dumps(doc))
        g.set_binary_blob(bytes(b.data))
        return b"".join(g.save_to_bytes())

    def peak(fn) -> float:
        tracemalloc.start()
        fn()
        peak_bytes = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        return peak_bytes / 2**20

    out = _pyg()
    reread = pygltflib.GLTF2.load_from_bytes(out)
    ok = reread.binary_blob() == bytes(b.data) and len(reread.accessors) == len(doc["accessors"])
    return {"file_mb": round(len(data) / 2**20, 1), "ours_s": round(_best(ours, reps), 3),
            "pygltflib_s": round(_best(_pyg, reps), 3), "ours_peak_mb": round(peak(ours), 1),
            "pygltflib_peak_mb": round(peak(_pyg), 1), "pygltflib_roundtrip_ok": ok}


def _copy_bin(b):
    from amm_lightning.io.glb_writer import BinChunk

    c = BinChunk()
    c.data = bytearray(b.data)
    c.views = [dict(v) for v in b.views]
    c.accessors = [dict(a) for a in b.accessors]
    return c


def ema_case(preset: str, reps: int) -> dict:
    from torch.optim.swa_utils import AveragedModel, get_ema_avg_fn, get_ema_multi_avg_fn

    from amm_lightning.models.dymesh_vae import DyMeshVAEFlex
    from amm_lightning.modules.ema import EMA

    net = DyMeshVAEFlex(preset=preset)
    module = torch.nn.Module()
    module.net = net  # what WeightAveraging deep-copies: the whole LightningModule
    params = sum(p.numel() for p in net.parameters())
    ours = EMA(0.999)
    ours.init_from(net)
    theirs = AveragedModel(module, use_buffers=True, avg_fn=get_ema_avg_fn(0.999))
    theirs.update_parameters(module)  # the first call only copies
    # WeightAveraging(multi_avg_fn=...): the foreach variant, not what EMAWeightAveraging uses
    multi = AveragedModel(module, use_buffers=True, multi_avg_fn=get_ema_multi_avg_fn(0.999))
    multi.update_parameters(module)

    def step_ours():
        ours.update(net, step=10)

    def step_theirs():
        theirs.update_parameters(module)

    return {"params_m": round(params / 1e6, 2), "ours_ms": round(1e3 * _best(step_ours, reps), 2),
            "lightning_ms": round(1e3 * _best(step_theirs, reps), 2),
            "lightning_multi_avg_ms": round(1e3 * _best(lambda: multi.update_parameters(module), reps), 2),
            "ours_copy_mb": round(sum(t.numel() * t.element_size() for t in ours.shadow.values()) / 2**20, 1),
            "lightning_copy_mb": round(sum(t.numel() * t.element_size() for t in
                                           [*theirs.module.parameters(), *theirs.module.buffers()]) / 2**20, 1)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--vertices", type=int, default=50176)
    p.add_argument("--frames", type=int, default=64)
    p.add_argument("--ema-preset", default="paper")
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    print("glb:", glb_case(args.vertices, args.frames, args.reps), flush=True)
    print("ema:", ema_case(args.ema_preset, max(args.reps, 10)), flush=True)
    print(f"peak RSS {peak_rss_mb():.0f} MB")


if __name__ == "__main__":
    main()
