"""One DyMeshVAE-Flex training step on CPU, broken down by part, forward and backward, with
counted FLOPs and the share of this machine's GEMM peak each part reaches.

    OMP_NUM_THREADS=1 python bench/profile_vae.py --preset tiny --n 4096 --batch 2 --frames 16
    OMP_NUM_THREADS=1 python bench/profile_vae.py --preset paper ...
    OMP_NUM_THREADS=1 python bench/profile_vae.py --preset tiny --compile   # + torch.compile
    python bench/profile_vae.py --preset demo --n 2048 --batch 4 --frames 32 --set min_tokens=256

The step is what training does (bench/official_compare.py's loss: mean L2 per vertex + 1e-6
x KL mean; AdamW; the topology plan built before, as a loader worker hands it over), on the
grid mesh of bench/vae_bench.py. Parts: PLTA (plta.*), Sync attention (the encoder's
cross-attention sync_enc and the decoder's self-attention blocks dec.*), FPS, decoder
cross-attention (dec_cross), embeddings (Fourier point embeddings), heads (latent / moment /
output linears and their norms), other (chunking, TDGW blend, gathers, loss), optimiser
(zero_grad + AdamW step).

How: torch.profiler around one step; each part's forward runs inside a record_function range
(module hooks; FPS wrapped), every op inside gets the part, and each backward node is booked
to the part whose forward op made it (same autograd sequence number). Per part: forward and
backward seconds (profiled, so a little above the plain step), of which in GEMM-like kernels
(mm, addmm, bmm, baddbmm, SDPA) versus everything else (norms, activations, elementwise,
copies), FLOPs by torch.utils.flop_counter's formulas (forward + backward, see _PartFlops), GFLOP/s and % of the fp32
GEMM peak measured first (a 2048^3 matmul). The plain (unprofiled) step time is printed too.
``--compile``: the same step with the network torch.compile'd (inductor), compile time, steady
step time and the loss difference to eager over the same steps from the same weights.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

# preset -> the Hydra experiment whose model.net is profiled (conf/ is the one source of the fields);
# "paper" is the network at its defaults
PRESETS = {"tiny": "vae_tiny", "demo": "vae_demo", "paper": None}
GEMM_OPS = ("aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm", "aten::_scaled_dot_product",
            "aten::_flash_attention", "aten::_efficient_attention", "aten::linear_backward")
PART_ORDER = ("PLTA", "Sync attention", "FPS", "decoder cross-attention", "embeddings", "heads", "other",
              "optimiser")


def part_of(name: str) -> str:
    """Module path inside DyMeshVAEFlex -> part."""
    top = name.split(".")[0]
    return {"plta": "PLTA", "sync_enc": "Sync attention", "dec": "Sync attention",
            "dec_cross": "decoder cross-attention", "vertex_embed": "embeddings",
            "traj_embed": "embeddings"}.get(top, "heads" if top else "other")


def net_fields(preset: str) -> dict:
    """DyMeshVAEFlex keyword arguments of a preset: the experiment's composed model.net."""
    if PRESETS[preset] is None:
        return {"preset": "paper"}
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    with initialize_config_dir(config_dir=str(Path(__file__).resolve().parents[1] / "conf"), version_base="1.3"):
        cfg = compose("train", overrides=[f"experiment={PRESETS[preset]}"])
    fields = OmegaConf.to_container(cfg.model.net, resolve=True)
    fields.pop("_target_", None)
    return fields


def build(preset: str, n: int, batch: int, frames: int, seed: int = 0, overrides: dict | None = None):
    from vae_bench import grid_mesh, make_batch

    from amm_lightning.models.dymesh_vae import DyMeshVAEFlex

    torch.manual_seed(seed)
    v, f = grid_mesh(n)
    b = make_batch(v, f, batch, frames)
    net = DyMeshVAEFlex(**{**net_fields(preset), **(overrides or {})})
    plan = net.plta_plan(b["vertex_mask"], b["edge_index"])
    return net, b, plan


def make_step(net, b, plan, seed: int = 0, dtype: str = "fp32"):
    from amm_lightning.modules.losses import gaussian_kl

    opt = torch.optim.AdamW(net.parameters(), lr=2e-4)
    gen = torch.Generator().manual_seed(seed)

    def forward():
        torch.manual_seed(int(torch.randint(0, 2 ** 31, (1,), generator=gen)))  # posterior noise
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=dtype == "bf16"):  # Lightning's bf16-mixed
            out = net(b["vertices"], b["vertex_mask"], b["edge_index"], normals=b["normals"], plan=plan)
        kl = gaussian_kl(out.mu, out.logvar, out.token_mask, out.chunk_mask, reduction="mean")
        return (out.vertices_rec.float() - b["vertices"]).norm(dim=-1).mean() + 1e-6 * kl.mean()

    def optimise():
        opt.step()
        opt.zero_grad(set_to_none=True)
    return forward, optimise


def plain_step_seconds(forward, optimise, steps: int) -> float:
    times = []
    for i in range(steps + 1):  # the first is a warm-up
        t = time.perf_counter()
        forward().backward()
        optimise()
        times.append(time.perf_counter() - t)
    return min(times[1:])


def _hooks(net, rf_stack):
    from torch.autograd.profiler import record_function

    handles = []
    for name, m in net.named_children():
        mods = list(m.named_children()) if isinstance(m, torch.nn.ModuleList) else [("", m)]
        for sub, mod in mods:
            label = f"part::{part_of(name)}"

            def pre(_m, _a, label=label):
                r = record_function(label)
                r.__enter__()
                rf_stack.append(r)

            def post(_m, _a, _o):
                rf_stack.pop().__exit__(None, None, None)
            handles += [mod.register_forward_pre_hook(pre), mod.register_forward_hook(post)]
    return handles


def _subtree(e):
    stack = [e]
    while stack:
        x = stack.pop()
        yield x
        stack.extend(x.cpu_children)


def profile_parts(net, forward, optimise) -> dict:
    """{part: {fwd, bwd, fwd_gemm, bwd_gemm}} seconds from one profiled step."""
    import amm_lightning.models.dymesh_vae as dv
    from torch.autograd.profiler import record_function
    from torch.profiler import ProfilerActivity, profile

    fps = dv.farthest_point_sampling

    def fps_ranged(*a, **k):
        with record_function("part::FPS"):
            return fps(*a, **k)
    dv.farthest_point_sampling = fps_ranged
    rf_stack: list = []
    handles = _hooks(net, rf_stack)
    try:
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            with record_function("step::forward"):
                loss = forward()
            with record_function("step::backward"):
                loss.backward()
            with record_function("part::optimiser"):
                optimise()
    finally:
        dv.farthest_point_sampling = fps
        for h in handles:
            h.remove()
    out: dict = defaultdict(lambda: defaultdict(float))
    seq_part: dict[int, str] = {}
    events = prof.events()
    totals = {}
    for e in events:
        if e.name.startswith("step::") or e.name == "part::optimiser":
            totals[e.name] = e.cpu_time_total / 1e6
        if not e.name.startswith("part::"):
            continue
        part = e.name[len("part::"):]
        kind = "bwd" if part == "optimiser" else "fwd"
        out[part][kind] += e.cpu_time_total / 1e6
        for x in _subtree(e):
            if x is not e and x.sequence_nr >= 0:
                seq_part.setdefault(x.sequence_nr, part)
            if x is not e and x.name.startswith(GEMM_OPS):
                out[part][f"{kind}_gemm"] += x.self_cpu_time_total / 1e6
    for e in events:
        if e.name.startswith("autograd::engine::evaluate_function:"):
            part = seq_part.get(e.sequence_nr, "other")
            out[part]["bwd"] += e.cpu_time_total / 1e6
            out[part]["bwd_gemm"] += sum(x.self_cpu_time_total for x in _subtree(e)
                                         if x.name.startswith(GEMM_OPS)) / 1e6
    out["optimiser"]["fwd"] = 0.0
    out["other"]["fwd"] += totals.get("step::forward", 0.0) - sum(
        v["fwd"] for k, v in out.items() if k not in ("other", "optimiser"))
    booked = sum(v["bwd"] for k, v in out.items() if k not in ("optimiser",))
    out["other"]["bwd"] += max(0.0, totals.get("step::backward", 0.0) - booked)  # engine overhead
    return {"parts": out, "totals": totals}


class _PartFlops:
    """FLOPs per part (torch.utils.flop_counter's formulas, every op that has one): forward ops
    are booked to the part running (module hooks); backward ops to the part whose forward made
    the autograd node being evaluated (nodes marked by walking the graph after each part)."""

    def __init__(self, net):
        from torch.utils._python_dispatch import TorchDispatchMode
        from torch.utils.flop_counter import flop_registry

        self.flops: dict = defaultdict(float)
        self.marks: dict[int, str] = {}
        self.current: list[str] = []
        self.handles = []
        me = self

        class Mode(TorchDispatchMode):
            def __torch_dispatch__(self, func, types, args=(), kwargs=None):
                out = func(*args, **(kwargs or {}))
                formula = flop_registry.get(func._overloadpacket)
                if formula is not None:
                    node = torch._C._current_autograd_node()
                    if node is not None:
                        key = (me.marks.get(node._sequence_nr(), "other"), "bwd")
                    else:
                        key = (me.current[-1] if me.current else "other", "fwd")
                    me.flops[key] += formula(*args, **(kwargs or {}), out_val=out)
                return out
        self.mode = Mode()
        for name, m in net.named_children():
            mods = list(m.children()) if isinstance(m, torch.nn.ModuleList) else [m]
            for mod in mods:
                self.handles += [mod.register_forward_pre_hook(self._pre(part_of(name))),
                                 mod.register_forward_hook(self._post())]

    def _walk(self, tensors, part: str) -> None:
        stack = [t.grad_fn for t in tensors if isinstance(t, torch.Tensor) and t.grad_fn is not None]
        while stack:
            node = stack.pop()
            if node is None or node._sequence_nr() in self.marks:
                continue
            self.marks[node._sequence_nr()] = part
            stack.extend(n for n, _ in node.next_functions)

    @staticmethod
    def _tensors(x) -> list:
        if isinstance(x, torch.Tensor):
            return [x]
        if isinstance(x, (tuple, list)):
            return [t for y in x for t in _PartFlops._tensors(y)]
        return []

    def _pre(self, part: str):
        def pre(_m, args):
            self._walk(self._tensors(args), "other")  # what came before belongs to others
            self.current.append(part)
        return pre

    def _post(self):
        def post(_m, _a, out):
            self._walk(self._tensors(out), self.current.pop())
        return post

    def close(self) -> None:
        for h in self.handles:
            h.remove()


def count_flops(net, forward) -> dict[str, tuple[float, float]]:
    """{part: (forward FLOPs, forward + backward FLOPs)} of one step."""
    counter = _PartFlops(net)
    try:
        with counter.mode:
            loss = forward()
            loss.backward()
    finally:
        counter.close()
    net.zero_grad(set_to_none=True)
    parts = {p for p, _ in counter.flops}
    out = {p: (counter.flops[(p, "fwd")], counter.flops[(p, "fwd")] + counter.flops[(p, "bwd")]) for p in parts}
    out["total"] = (sum(v[0] for v in out.values()), sum(v[1] for v in out.values()))
    return out


def report(preset: str, args, peak: float) -> None:
    net, b, plan = build(preset, args.n, args.batch, args.frames, overrides=args.set)
    forward, optimise = make_step(net, b, plan, dtype=args.dtype)
    plain = plain_step_seconds(forward, optimise, args.steps)
    prof = profile_parts(net, forward, optimise)
    flops = count_flops(net, forward)
    parts, totals = prof["parts"], prof["totals"]
    print(f"\npreset {preset}: {sum(p.numel() for p in net.parameters()) / 1e6:.2f} M parameters, N={args.n} "
          f"B={args.batch} T={args.frames} {args.dtype}, PLTA {plan.mode}; plain step {plain:.3f} s (min of "
          f"{args.steps}), profiled: forward {totals.get('step::forward', 0):.3f} s, backward "
          f"{totals.get('step::backward', 0):.3f} s, optimiser {totals.get('part::optimiser', 0):.3f} s")
    head = ["part", "fwd s", "bwd s", "total", "share", "gemm s", "other s", "GFLOP", "GFLOP/s", "% peak"]
    w = [24, 7, 7, 7, 6, 7, 8, 7, 8, 7]
    print("  ".join(h.rjust(x) if i else h.ljust(x) for i, (h, x) in enumerate(zip(head, w))))
    grand = sum(v["fwd"] + v["bwd"] for v in parts.values())
    for name in PART_ORDER:
        v = parts.get(name, {})
        tot = v.get("fwd", 0.0) + v.get("bwd", 0.0)
        gemm = v.get("fwd_gemm", 0.0) + v.get("bwd_gemm", 0.0)
        gf = flops.get(name, (0.0, 0.0))[1] / 1e9
        rate = gf / tot if tot > 0 else 0.0
        cells = [name, f"{v.get('fwd', 0):.3f}", f"{v.get('bwd', 0):.3f}", f"{tot:.3f}", f"{tot / grand:.0%}",
                 f"{gemm:.3f}", f"{tot - gemm:.3f}", f"{gf:.2f}", f"{rate:.1f}", f"{rate / peak:.0%}"]
        print("  ".join(c.rjust(x) if i else c.ljust(x) for i, (c, x) in enumerate(zip(cells, w))))
    gf_all = flops.get("total", (0.0, 0.0))[1] / 1e9
    print(f"all: {gf_all:.2f} GFLOP counted in {plain:.3f} s plain = {gf_all / plain:.1f} GFLOP/s, "
          f"{gf_all / plain / peak:.0%} of the {peak:.0f} GFLOP/s GEMM peak; at the peak the step would "
          f"take {gf_all / peak:.3f} s ({plain / max(gf_all / peak, 1e-9):.1f}x below today's step)")


def compile_check(preset: str, args) -> None:
    """Eager vs torch.compile (inductor): losses over the same steps, compile and step time."""
    results = {}
    for mode in ("eager", "compiled"):
        net, b, plan = build(preset, args.n, args.batch, args.frames, overrides=args.set)
        if mode == "compiled":
            net.compile()  # in place, as modules/base.py does for model.compile=true
        forward, optimise = make_step(net, b, plan)
        losses, times = [], []
        for _ in range(args.steps + 1):
            t = time.perf_counter()
            loss = forward()
            loss.backward()
            optimise()
            times.append(time.perf_counter() - t)
            losses.append(loss.item())
        results[mode] = (losses, times)
    (le, te), (lc, tc) = results["eager"], results["compiled"]
    diff = max(abs(a - c) for a, c in zip(le, lc))
    print(f"\ntorch.compile, preset {preset}: first step (compile) {tc[0]:.1f} s vs eager {te[0]:.2f} s; "
          f"steady step {min(tc[1:]):.3f} s vs eager {min(te[1:]):.3f} s; max |loss diff| over "
          f"{len(le)} steps {diff:.2e} (losses eager {[f'{x:.6f}' for x in le]})")
    steady_gain = min(te[1:]) - min(tc[1:])
    if steady_gain > 0:
        print(f"  break-even after {(tc[0] - te[0]) / steady_gain:.0f} steps (compile time / per-step gain)")
    else:
        print("  compiled steps are not faster: no break-even")


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", nargs="+", default=["tiny", "paper"], choices=list(PRESETS))
    p.add_argument("--n", type=int, default=4096)
    p.add_argument("--batch", type=int, default=2)
    p.add_argument("--frames", type=int, default=16)
    p.add_argument("--steps", type=int, default=2, help="plain steps timed after a warm-up")
    p.add_argument("--dtype", default="fp32", choices=["fp32", "bf16"],
                   help="bf16: the forward under torch.autocast(cpu, bfloat16), as trainer.precision=bf16-mixed")
    p.add_argument("--compile", action="store_true", help="also measure torch.compile (inductor)")
    p.add_argument("--no-profile", action="store_true", help="only the --compile measurement")
    p.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE",
                   help="DyMeshVAEConfig fields over the preset, e.g. plta_impl=sparse (values parsed as JSON)")
    args = p.parse_args(argv)
    from bench_utils import gemm_gflops, parse_fields

    args.set = parse_fields(args.set, "--set")

    up = lambda: subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()  # noqa: E731
    print(f"load: {up()}; torch threads {torch.get_num_threads()}")
    peak = gemm_gflops(dtype=torch.bfloat16 if args.dtype == "bf16" else torch.float32)
    print(f"GEMM peak ({args.dtype} 2048^3 matmul, this thread count): {peak:.1f} GFLOP/s")
    for preset in args.preset:
        if not args.no_profile:
            report(preset, args, peak)
        if args.compile:
            compile_check(preset, args)
    print(f"\nload after: {up()}")


if __name__ == "__main__":
    main()
