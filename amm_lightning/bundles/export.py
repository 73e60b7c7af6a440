"""Lightning checkpoint -> user bundle (amm-export's work; amm_lightning/export.py is its
command line). The network config comes from the run folder's ``config_resolved.yaml``
(written by train.py): the checkpoint's own folder, or the run folder when the checkpoint
sits in ``checkpoints/``; no folder above the run folder is searched. The checkpoint is read
with read_checkpoint (``torch.load(weights_only=True)`` only); the bundle written is loaded
back under the user-side rules before export returns."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import torch

from amm_lightning.bundles.bundle import load_bundle, write_bundle_config
from amm_lightning.bundles.checkpoint import read_checkpoint
from amm_lightning.bundles.errors import BundleError
from amm_lightning.bundles.layout import CONFIG_NAME, LATENT_STATS_NAME, LATENT_STATS_WEIGHTS_NAME, WEIGHTS_NAME
from amm_lightning.bundles.registry import network_name_for_target
from amm_lightning.bundles.sgtt import complete_sgtt_bundle, read_out_pooled_text
from amm_lightning.modules.caption_bank import CHECKPOINT_KEY as TEXT_READOUT_KEY

RUN_CONFIG_NAME = "config_resolved.yaml"


def find_run_config(ckpt: Path) -> Path:
    """config_resolved.yaml of the checkpoint's run: next to it, or one level up when the
    checkpoint is in the run's checkpoints/ folder. Nothing further up is looked at: a config
    found in some parent folder would describe a different network."""
    ckpt = Path(ckpt)
    folders = [ckpt.parent]
    if ckpt.parent.name == "checkpoints":
        folders.append(ckpt.parent.parent)
    for folder in folders:
        cand = folder / RUN_CONFIG_NAME
        if cand.is_file():
            return cand
    raise BundleError(f"{ckpt}: no {RUN_CONFIG_NAME} in {' or '.join(str(f) for f in folders)}; "
                      "pass --config with the run's resolved config")


def read_net_config(config_path: Path) -> tuple[str, dict]:
    """The run config's model.net -> (registered class name, kwargs)."""
    from omegaconf import OmegaConf  # yaml safe loader: no object tags

    config_path = Path(config_path)
    if not config_path.is_file():
        raise BundleError(f"{config_path}: run config not found")
    try:
        run_cfg = OmegaConf.load(config_path)
        net_cfg = OmegaConf.to_container(run_cfg.model.net, resolve=True)
    except Exception as e:
        raise BundleError(f"{config_path}: cannot read model.net ({type(e).__name__}: {e})") from None
    if not isinstance(net_cfg, dict) or not isinstance(net_cfg.get("_target_"), str):
        raise BundleError(f"{config_path}: model.net has no _target_ naming the network")
    name = network_name_for_target(net_cfg.pop("_target_"), str(config_path))
    return name, net_cfg


def _net_state_dict(checkpoint: dict, use_ema: bool, where: str) -> tuple[dict[str, torch.Tensor], bool]:
    state = checkpoint.get("state_dict")
    if not isinstance(state, dict):
        raise BundleError(f"{where}: checkpoint has no state_dict")
    sd = {k[len("net."):]: v for k, v in state.items() if k.startswith("net.")}
    if not sd:
        raise BundleError(f"{where}: state_dict has no 'net.' entries (not a VAELitModule checkpoint?)")
    ema = checkpoint.get("ema_state_dict")
    used_ema = False
    if use_ema and isinstance(ema, dict) and ema.get("shadow"):
        for name, value in ema["shadow"].items():
            if name in sd:
                sd[name] = value.to(sd[name].dtype)
        used_ema = True
    # compiled nets prefix parameter names with _orig_mod.
    sd = {k.replace("_orig_mod.", ""): v.contiguous() for k, v in sd.items()}
    for k, v in sd.items():
        if not isinstance(v, torch.Tensor):
            raise BundleError(f"{where}: state_dict entry net.{k} is a {type(v).__name__}, not a tensor")
    return sd, used_ema


def _replace_atomically(write, path: Path) -> None:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def check_export_target(out_dir: str | Path, overwrite: bool, how: str = "pass --overwrite") -> None:
    """Refuse to write into a folder that already holds something (a bundle that cached latents
    or an SGTT were made with, or anything else) unless told to overwrite: BundleError naming
    the folder and ``how`` to overwrite."""
    out = Path(out_dir)
    if overwrite or not out.exists():
        return
    if not out.is_dir():
        raise BundleError(f"{out}: exists and is not a folder; choose another bundle folder")
    if any(out.iterdir()):
        what = "a bundle" if (out / CONFIG_NAME).is_file() or (out / WEIGHTS_NAME).is_file() else "files"
        raise BundleError(f"{out}: already holds {what}; {how} to replace it, or choose another folder")


def export_bundle(ckpt_path: str | Path, out_dir: str | Path, config_path: str | Path | None = None,
                  use_ema: bool = True, overwrite: bool = False, text_readout: bool = True,
                  text_calibration: bool = True) -> Path:
    """Write the bundle, then load it back the way users will (checks kwargs, names, shapes).
    An out_dir that already holds files is refused unless ``overwrite``. An SGTT checkpoint with a
    text read-out record gets its pooled text MLP read out linearly (models/text_readout.py) unless
    ``text_readout`` is False (the network as trained), and the read-out's calibration unless
    ``text_calibration`` is False."""
    from safetensors.torch import save_file

    check_export_target(out_dir, overwrite)
    ckpt_path = Path(ckpt_path)
    checkpoint = read_checkpoint(ckpt_path)  # refuses missing / empty / truncated / pickles
    name, kwargs = read_net_config(Path(config_path) if config_path else find_run_config(ckpt_path))
    state_dict, used_ema = _net_state_dict(checkpoint, use_ema, str(ckpt_path))
    meta = {}
    if name == "SGTT" and text_readout and checkpoint.get(TEXT_READOUT_KEY) is not None:
        kwargs, state_dict, meta["text_readout"] = read_out_pooled_text(
            kwargs, state_dict, checkpoint[TEXT_READOUT_KEY], str(ckpt_path), calibrate=text_calibration)

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    _replace_atomically(lambda p: save_file(state_dict, str(p)), out / WEIGHTS_NAME)
    write_bundle_config(out, name, kwargs, ema=used_ema,
                        global_step=int(checkpoint.get("global_step", -1)),
                        source_checkpoint=str(ckpt_path.resolve()), **meta)
    # LatentStatsCallback writes the stats into the checkpoint folder
    for folder in (ckpt_path.parent, ckpt_path.parent.parent):
        if (folder / LATENT_STATS_NAME).is_file():
            for fname in (LATENT_STATS_NAME, LATENT_STATS_WEIGHTS_NAME):
                if (folder / fname).is_file():
                    _replace_atomically(lambda p, f=fname: shutil.copyfile(folder / f, p), out / fname)
            break
    if name == "SGTT":  # GEN-MODULE: record (and copy in) the VAE bundle the SGTT was trained on
        complete_sgtt_bundle(out, checkpoint.get("sgtt_conditioning"),
                             latent_stats=checkpoint.get("sgtt_latent_stats"))  # its own statistics
    load_bundle(out)  # what we wrote must load under the user-side rules
    return out
