"""Does DyMeshVAE-Flex learn? The three fixes of issue 9, alone and together, on the demo data.

Trains ``+experiment=vae_tiny`` for ``--steps`` optimizer steps through the real train
entry (``python -m amm_lightning.train``, one subprocess per configuration, exporting the
EMA bundle), evaluates each bundle on the test split with ``python -m amm_lightning.evaluate``
and prints test AVE, rho_abn^2 (tau = 2) and the static baseline (frame 0 for every frame).

    make demo-data                                       # data/demo
    python bench/vae_learning_bench.py                   # 1000 steps x 5 configurations
    python bench/vae_learning_bench.py --steps 50        # smoke check (minutes)
    python bench/vae_learning_bench.py --only old all    # a subset of the rows

Each fix is a set of Hydra overrides that restores the old behaviour:
    tokens    model.net.min_tokens=0 (tokens = round(N / 8), the paper's ratio, no floor)
    loss      model.rec_loss=mse model.kl_reduction=sum (the paper's MSE + a channel-summed KL)
    coverage  data.shuffle_buffer=16 (the old 16-sample buffer). The stream that restarted
              every epoch and the source-sorted shards have no switch any more: the old
              stream is not reproduced, so "coverage" measures the buffer size only
              (shards as `make demo-data` built them).
Rows: "old" (all three old), "+<fix>" (old except that fix), "all" (everything new, the
current defaults). Runs go under --out (default runs/vae_learning_bench/<row>); the table
is also written there as results.json and results.md.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
TEST_SUBSET = "DM_4096v_16f_test"

# overrides that put each fix back to the behaviour before issue 9
OLD = {
    "tokens": ["model.net.min_tokens=0"],
    "loss": ["model.rec_loss=mse", "model.kl_reduction=sum"],
    "coverage": ["data.shuffle_buffer=16"],
}


def rows() -> dict[str, list[str]]:
    """row name -> the fixes that are ON in it."""
    out = {"old": []}
    for fix in OLD:
        out[f"+{fix}"] = [fix]
    out["all"] = list(OLD)
    return out


def overrides_for(fixes_on: list[str]) -> list[str]:
    ov: list[str] = []
    for fix, old in OLD.items():
        if fix not in fixes_on:
            ov += old
    return ov


def chosen_rows(parser, only: list[str] | None, table: dict) -> list[str]:
    """--only's rows (all by default); an unknown name is a usage error."""
    chosen = only or list(table)
    unknown = [r for r in chosen if r not in table]
    if unknown:
        parser.error(f"unknown rows {unknown}; choose from {list(table)}")
    return chosen


def bench_env(threads: int | None) -> dict:
    """The environment of the row subprocesses (OMP_NUM_THREADS when --threads is given)."""
    env = dict(os.environ)
    if threads:
        env["OMP_NUM_THREADS"] = str(threads)
    return env


def run(cmd: list[str], log: Path, env: dict) -> float:
    """Run cmd with output to log; raise with the log's tail on failure. Returns seconds."""
    t0 = time.perf_counter()
    with log.open("w") as f:
        proc = subprocess.run(cmd, cwd=REPO, stdout=f, stderr=subprocess.STDOUT, env=env)
    if proc.returncode != 0:
        tail = "".join(log.read_text().splitlines(keepends=True)[-25:])
        raise SystemExit(f"vae_learning_bench: {' '.join(cmd[:4])} ... failed (exit {proc.returncode}), "
                         f"log {log}:\n{tail}")
    return time.perf_counter() - t0


def train_and_eval(name: str, fixes_on: list[str], args, env: dict) -> dict:
    out = (args.out / name).resolve()
    out.mkdir(parents=True, exist_ok=True)
    task = f"bench_{name.replace('+', 'with_')}"
    train_cmd = [
        sys.executable, "-m", "amm_lightning.train", "+experiment=vae_tiny",
        f"trainer.max_steps={args.steps}", f"seed={args.seed}", "export=true", "export_overwrite=true", f"task_name={task}",
        f"hydra.run.dir={out / 'run'}", f"paths.export_dir={out / 'export'}",
        f"data.data_dir={args.data_dir.resolve()}",
        # one checkpoint at the last step (export reads last.ckpt); validation off unless asked
        f"callbacks.model_checkpoint.every_n_train_steps={args.steps}",
        f"trainer.limit_val_batches={args.val_batches}", "~callbacks.latent_stats",
        *overrides_for(fixes_on), *args.extra,
    ]
    train_s = run(train_cmd, out / "train.log", env)
    result_json = out / "eval.json"
    eval_cmd = [sys.executable, "-m", "amm_lightning.evaluate", "--bundle", str(out / "export" / task),
                "--shards", str(args.data_dir / TEST_SUBSET), "--json", str(result_json), "--device", "cpu"]
    if args.test_batches:
        eval_cmd += ["--max-batches", str(args.test_batches)]
    run(eval_cmd, out / "eval.log", env)
    res = json.loads(result_json.read_text())
    m = res["metrics"]
    return {"row": name, "fixes_on": fixes_on, "steps": args.steps, "overrides": overrides_for(fixes_on),
            "test_ave": m["ave"], "static_ave": m.get("static_ave"), "rho_abn_2": m["rho_abn_2"],
            "num_samples": res["num_samples"], "train_seconds": round(train_s, 1)}


def format_table(results: list[dict]) -> str:
    head = "| row | tokens floor | loss l2+mean | coverage | test AVE | static AVE | AVE / static | rho_abn^2 | train s |"
    lines = [head, "|---" * (head.count("|") - 1) + "|"]
    for r in results:
        on = lambda fix: "new" if fix in r["fixes_on"] else "old"  # noqa: E731
        static = r["static_ave"]
        ratio = f"{r['test_ave'] / static:.3f}" if static else "-"
        lines.append(f"| {r['row']} | {on('tokens')} | {on('loss')} | {on('coverage')} | {r['test_ave']:.4f} | "
                     f"{static:.4f} | {ratio} | {r['rho_abn_2']:.4f} | {r['train_seconds']:.0f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=1000, help="optimizer steps per configuration")
    p.add_argument("--data-dir", type=Path, default=REPO / "data" / "demo",
                   help="demo shard root (make demo-data)")
    p.add_argument("--out", type=Path, default=REPO / "runs" / "vae_learning_bench")
    p.add_argument("--only", nargs="*", default=None, help=f"rows to run (of {list(rows())})")
    p.add_argument("--seed", type=int, default=42)
    p.add_argument("--val-batches", type=int, default=0, help="validation batches per epoch (0: none)")
    p.add_argument("--test-batches", type=int, default=0, help="cap on test batches (0: the whole split)")
    p.add_argument("--threads", type=int, default=None, help="OMP_NUM_THREADS for the runs")
    p.add_argument("extra", nargs="*", help="more Hydra overrides for every run (after --)")
    args = p.parse_args(argv)
    if args.steps < 1:
        p.error("--steps must be >= 1")
    if not (args.data_dir / TEST_SUBSET).is_dir():
        print(f"vae_learning_bench: error: {args.data_dir / TEST_SUBSET} not found (run `make demo-data`)",
              file=sys.stderr)
        return 2
    table = rows()
    chosen, env = chosen_rows(p, args.only, table), bench_env(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    results = []
    for name in chosen:
        print(f"[bench] {name}: {args.steps} steps, overrides {overrides_for(table[name]) or '(defaults)'}",
              flush=True)
        results.append(train_and_eval(name, table[name], args, env))
        print(f"[bench] {name}: test AVE {results[-1]['test_ave']:.4f}, static AVE "
              f"{results[-1]['static_ave']:.4f}, rho_abn^2 {results[-1]['rho_abn_2']:.4f}", flush=True)
    md = format_table(results)
    print(f"\nvae_tiny, {args.steps} steps, seed {args.seed}, test split {TEST_SUBSET} "
          f"({results[0]['num_samples']} samples), EMA weights\n{md}")
    (args.out / "results.json").write_text(json.dumps(results, indent=1))
    (args.out / "results.md").write_text(md + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
