"""Lightning checkpoint -> user bundle (safetensors weights + JSON), and loading it back.

    python -m amm_lightning.export runs/vae_64f/<run>/checkpoints/last.ckpt --out exports/vae_64f

Bundle layout::

    model.safetensors     network weights (EMA-averaged when the run kept an EMA)
    config.json           {"net": {"_target_": ..., kwargs}, "source_checkpoint", "global_step",
                           "ema": bool, "format_version"}
    latent_stats.json     per-channel latent mean/std for SGTT (+ .safetensors, float64),
                          copied when the run wrote them

The network config comes from the run folder's ``config_resolved.yaml`` (written by train.py);
the checkpoint itself is read with ``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import torch
from omegaconf import OmegaConf
from safetensors.torch import load_file, save_file

BUNDLE_FORMAT_VERSION = 1
WEIGHTS_NAME = "model.safetensors"
CONFIG_NAME = "config.json"
LATENT_STATS_NAME = "latent_stats.json"
# a bundle's config names the class to build; only networks of this package are admitted,
# so a bundle from elsewhere cannot make us call an arbitrary function
ALLOWED_TARGET_PREFIX = "amm_lightning.models."


def _find_run_config(ckpt: Path) -> Path:
    for parent in [ckpt.parent, *ckpt.parents]:
        cand = parent / "config_resolved.yaml"
        if cand.is_file():
            return cand
        if parent == parent.parent:
            break
    raise FileNotFoundError(f"no config_resolved.yaml in any folder above {ckpt}; "
                            "pass --config with the run's resolved config")


def _net_state_dict(checkpoint: dict, use_ema: bool) -> tuple[dict[str, torch.Tensor], bool]:
    sd = {k[len("net."):]: v for k, v in checkpoint["state_dict"].items() if k.startswith("net.")}
    if not sd:
        raise ValueError("checkpoint state_dict has no 'net.' entries: not a VAELitModule checkpoint?")
    ema = checkpoint.get("ema_state_dict")
    used_ema = False
    if use_ema and ema and ema.get("shadow"):
        for name, value in ema["shadow"].items():
            if name in sd:
                sd[name] = value.to(sd[name].dtype)
        used_ema = True
    # compiled nets prefix parameter names with _orig_mod.
    sd = {k.replace("_orig_mod.", ""): v.contiguous() for k, v in sd.items()}
    return sd, used_ema


def export_bundle(ckpt_path: str | Path, out_dir: str | Path, config_path: str | Path | None = None,
                  use_ema: bool = True) -> Path:
    ckpt_path = Path(ckpt_path)
    if not ckpt_path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {ckpt_path}")
    run_cfg = OmegaConf.load(config_path or _find_run_config(ckpt_path))
    net_cfg = OmegaConf.to_container(run_cfg.model.net, resolve=True)
    checkpoint = torch.load(ckpt_path, map_location="cpu", weights_only=True)
    state_dict, used_ema = _net_state_dict(checkpoint, use_ema)

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    save_file(state_dict, str(out / WEIGHTS_NAME))
    meta = {
        "format_version": BUNDLE_FORMAT_VERSION,
        "net": net_cfg,
        "ema": used_ema,
        "global_step": int(checkpoint.get("global_step", -1)),
        "source_checkpoint": str(ckpt_path.resolve()),
    }
    (out / CONFIG_NAME).write_text(json.dumps(meta, indent=2))
    # LatentStatsCallback writes the stats into the checkpoint folder
    for folder in (ckpt_path.parent, ckpt_path.parent.parent):
        if (folder / LATENT_STATS_NAME).is_file():
            for name in (LATENT_STATS_NAME, LATENT_STATS_NAME.replace(".json", ".safetensors")):
                if (folder / name).is_file():
                    shutil.copyfile(folder / name, out / name)
            break
    return out


def load_bundle(bundle_dir: str | Path, map_location: str = "cpu") -> tuple[torch.nn.Module, dict]:
    """-> (network in eval mode, config dict)."""
    import hydra

    bundle = Path(bundle_dir)
    cfg_file, weights = bundle / CONFIG_NAME, bundle / WEIGHTS_NAME
    for f in (cfg_file, weights):
        if not f.is_file():
            raise FileNotFoundError(f"bundle {bundle} lacks {f.name}")
    meta = json.loads(cfg_file.read_text())
    target = str(meta.get("net", {}).get("_target_", ""))
    if not target.startswith(ALLOWED_TARGET_PREFIX):
        raise ValueError(f"{cfg_file}: net _target_ {target!r} is not a network of {ALLOWED_TARGET_PREFIX}*")
    net = hydra.utils.instantiate(meta["net"], _convert_="object")
    missing, unexpected = net.load_state_dict(load_file(str(weights), device=map_location), strict=False)
    if missing or unexpected:
        raise ValueError(f"{weights}: weights do not match {target} "
                         f"(missing {missing[:5]}, unexpected {unexpected[:5]})")
    stats = bundle / LATENT_STATS_NAME
    if stats.is_file():
        meta["latent_stats"] = json.loads(stats.read_text())
    return net.eval(), meta


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint", help="Lightning .ckpt written by amm_lightning.train")
    p.add_argument("--out", required=True, help="bundle folder to write")
    p.add_argument("--config", default=None, help="run config (default: config_resolved.yaml above the checkpoint)")
    p.add_argument("--no-ema", action="store_true", help="export the raw weights, not the EMA")
    args = p.parse_args(argv)
    out = export_bundle(args.checkpoint, args.out, args.config, use_ema=not args.no_ema)
    print(f"bundle written to {out}")


if __name__ == "__main__":
    main()
