"""What limits the demo VAE on meshes it never saw? (issue 17) One row per training recipe.

Each row trains ``+experiment=vae_tiny`` through the real train entry with its Hydra
overrides (one subprocess per row, EMA bundle exported), then measures it twice:
the demo test split (``amm_lightning.evaluate``: AVE next to the static baseline) and the
reconstruction ladder on held-out meshes (``bench/vae_ladder.py``: the bundled alien and
three trimesh primitives, every motion of amm_lightning.ladder at 16 and 32 frames).

    make demo-data                                        # data/demo (and data/demo2, see --data-dir)
    python bench/vae_recipe_bench.py --only base mix      # rows by name, 800 steps each
    python bench/vae_recipe_bench.py --steps 1600 --only all

Rows (ROWS below) are diffs against the demo recipe of 2026-12-15 ("base"). Results go to
--out/<row>/ (train/eval/ladder logs and JSON) and --out/results.md.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))
from vae_learning_bench import bench_env, chosen_rows, run  # noqa: E402  (the VAE benches share these)

ROWS: dict[str, list[str]] = {
    "base": [],
    "mix": ["data=demo_mix"],                         # 16- and 32-frame windows in one stage
    "augment": ["data.motion_augment=0.5"],           # random rigid motion on half the clips
    "mix+augment": ["data=demo_mix", "data.motion_augment=0.5"],
    "width64": ["model.net.width=64"],
    "lr2e-3": ["model.optimizer.lr=2e-3"],
    "batch8": ["data.batch_size=8"],
    "kl0": ["model.kl_weight=0"],
}


def train_eval_ladder(name: str, overrides: list[str], args, env: dict) -> dict:
    out = (args.out / name).resolve()
    out.mkdir(parents=True, exist_ok=True)
    task = f"recipe_{name.replace('+', '_')}"
    data_dir = (args.data_dir_of.get(name) or args.data_dir).resolve()
    bundle = out / "export" / task
    train_s = 0.0
    if not (bundle / "config.json").is_file() or args.retrain:
        train_s = run([
            sys.executable, "-m", "amm_lightning.train", "+experiment=vae_tiny", f"trainer.max_steps={args.steps}",
            f"seed={args.seed}", "export=true", f"task_name={task}", f"hydra.run.dir={out / 'run'}",
            f"paths.export_dir={out / 'export'}", f"data.data_dir={data_dir}",
            f"callbacks.model_checkpoint.every_n_train_steps={args.steps}", "trainer.limit_val_batches=0",
            "~callbacks.latent_stats", *overrides, *args.extra], out / "train.log", env)
    run([sys.executable, "-m", "amm_lightning.evaluate", "--bundle", str(bundle), "--shards",
         str(args.test_dir / "DM_4096v_16f_test"), "--json", str(out / "eval.json"), "--device", "cpu"],
        out / "eval.log", env)
    run([sys.executable, str(REPO / "bench" / "vae_ladder.py"), "--bundle", str(bundle), "--frames",
         *map(str, args.ladder_frames), "--json", str(out / "ladder.json"), "--out", str(out / "sheets"),
         "--threads", str(args.threads or 2)], out / "ladder.log", env)
    return {**row_scores(name, out), "overrides": overrides, "data_dir": str(data_dir), "steps": args.steps,
            "train_seconds": round(train_s, 1)}


def row_scores(name: str, out: Path) -> dict:
    """A finished row's figures from its eval.json and ladder.json."""
    ev = json.loads((out / "eval.json").read_text())["metrics"]
    lad = json.loads((out / "ladder.json").read_text())
    return {"row": name, "test_ave": ev["ave"], "test_static": ev["static_ave"], "test_rho2": ev["rho_abn_2"],
            "train_seconds": 0.0, "ladder": lad["summary"], "half_turns_32f": half_turn_rho2(lad)}


HALF_TURNS = ("rotate_x_half", "rotate_z_half", "spin_y")


def half_turn_rho2(ladder: dict) -> float | None:
    """rho_abn^2 against the rest pose of the 32-frame half turns, averaged over the meshes
    (the hardest rungs: ground truth 0, issue 17's target 0.005); None without 32-frame rungs."""
    vals = [r["rho2_rest_rec"] for r in ladder.get("rungs", []) if r["motion"] in HALF_TURNS and r["frames"] == 32]
    return sum(vals) / len(vals) if vals else None


def format_table(results: list[dict], motions=("translate_x", "hop", "spin_y", "rotate_x_small", "sway",
                                               "bend", "twist", "stretch")) -> str:
    head = ("| row | test AVE / static | ladder all | worst | rho2 rest (rec) | "
            + " | ".join(motions) + " | half turns 32f rho2 | train s |")
    lines = [head, "|---" * (head.count("|") - 1) + "|"]
    for r in results:
        lad = r["ladder"]
        lines.append(f"| {r['row']} | {r['test_ave']:.4f} / {r['test_static']:.4f} = {r['test_ave'] / r['test_static']:.2f} | "
                     f"{lad['all']['ratio']:.2f} | {lad['all']['worst_ratio']:.2f} | {lad['all']['rho2_rest_rec']:.4f} | "
                     + " | ".join(f"{lad[m]['ratio']:.2f}" if m in lad else "-" for m in motions)
                     + (f" | {r['half_turns_32f']:.4f}" if r.get("half_turns_32f") is not None else " | -")
                     + f" | {r['train_seconds']:.0f} |")
    return "\n".join(lines)


def report(out: Path, only: list[str] | None) -> int:
    """The table of finished rows (their eval.json + ladder.json), in --only order or by name."""
    names = only or sorted(p.name for p in out.iterdir() if (p / "ladder.json").is_file())
    results = []
    for name in names:
        d = out / name
        if not ((d / "eval.json").is_file() and (d / "ladder.json").is_file()):
            print(f"vae_recipe_bench: {d}: not finished, left out", file=sys.stderr)
            continue
        results.append(row_scores(name, d))
    print(format_table(results))
    return 0 if results else 1


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--steps", type=int, default=800)
    p.add_argument("--data-dir", type=Path, default=REPO / "data" / "demo", help="training shards")
    p.add_argument("--data-dir-of", nargs="*", default=[], metavar="ROW=DIR",
                   help="another shard root for some rows (e.g. meshes=data/demo2)")
    p.add_argument("--test-dir", type=Path, default=REPO / "data" / "demo",
                   help="the shard root whose DM_4096v_16f_test every row is scored on")
    p.add_argument("--rows", nargs="*", default=[], metavar="NAME=OVERRIDES",
                   help="extra rows: NAME='a=1 b=2' (space-separated Hydra overrides)")
    p.add_argument("--only", nargs="*", default=None)
    p.add_argument("--ladder-frames", nargs="+", type=int, default=[16, 32])
    p.add_argument("--out", type=Path, default=REPO / "runs" / "vae_recipe_bench")
    p.add_argument("--seed", type=int, default=42)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--retrain", action="store_true", help="train again even where a bundle exists")
    p.add_argument("--report", action="store_true",
                   help="no runs: the table of the rows already under --out (all, or --only)")
    p.add_argument("extra", nargs="*", help="more Hydra overrides for every row (after --)")
    args = p.parse_args(argv)
    if args.report:
        return report(args.out, args.only)
    rows = dict(ROWS)
    for spec in args.rows:
        name, _, ov = spec.partition("=")
        rows[name] = ov.split()
    args.data_dir_of = {k: Path(v) for k, _, v in (s.partition("=") for s in args.data_dir_of)}
    chosen, env = chosen_rows(p, args.only, rows), bench_env(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    results = []
    for name in chosen:
        t0 = time.time()
        print(f"[recipe] {name}: {args.steps} steps, {rows[name] or '(demo defaults)'}", flush=True)
        results.append(train_eval_ladder(name, rows[name], args, env))
        r = results[-1]
        print(f"[recipe] {name}: test {r['test_ave']:.4f} / static {r['test_static']:.4f}; ladder "
              f"{r['ladder']['all']['ratio']:.2f} x static (worst {r['ladder']['all']['worst_ratio']:.2f}) "
              f"[{time.time() - t0:.0f} s]", flush=True)
        (args.out / "results.json").write_text(json.dumps(results, indent=1))
    md = format_table(results)
    print(f"\nvae_tiny, {args.steps} steps, seed {args.seed}; ladder ratios are AVE / static per motion\n{md}")
    (args.out / "results.md").write_text(md + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
