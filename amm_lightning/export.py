"""Lightning checkpoint -> user bundle (safetensors weights + JSON).

    amm-export runs/vae_64f/<run>/checkpoints/last.ckpt --out exports/vae_64f [--config FILE]

Bundle layout (format_version 2, read back by amm_lightning.bundles.load_bundle)::

    model.safetensors     network weights (EMA-averaged when the run kept an EMA)
    config.json           {"format_version": 2, "net": {"class": "DyMeshVAEFlex", "kwargs": {...}},
                           "ema": bool, "global_step": int, "source_checkpoint": str}
    latent_stats.json     per-channel latent mean/std for SGTT (+ .safetensors, float64),
                          copied when the run wrote them

The network config comes from the run folder's ``config_resolved.yaml`` (written by train.py):
the checkpoint's own folder, or the run folder when the checkpoint sits in ``checkpoints/``;
an --out folder that already holds files is refused unless ``--overwrite``;
no folder above the run folder is searched (pass --config otherwise). The checkpoint is read
with ``torch.load(weights_only=True)`` only. Refusals are one line and exit status 2
(``--debug`` shows the traceback).
"""

from __future__ import annotations

import argparse

from amm_lightning.bundles import RUN_CONFIG_NAME, cli_errors, export_bundle


def build_parser() -> argparse.ArgumentParser:
    from data_prep.helpfmt import DefaultsHelpFormatter

    p = argparse.ArgumentParser(prog="amm-export", description=__doc__.split("\n\n")[0], formatter_class=DefaultsHelpFormatter)
    p.add_argument("checkpoint", help="Lightning .ckpt written by amm_lightning.train")
    p.add_argument("--out", required=True, help="bundle folder to write")
    p.add_argument("--config", default=None,
                   help=f"run config (None: {RUN_CONFIG_NAME} next to the checkpoint or in its run folder)")
    p.add_argument("--no-ema", action="store_true", help="export the raw weights, not the EMA")
    p.add_argument("--raw-text-head", action="store_true",
                   help="SGTT: keep the pooled text MLP as trained (no linear read-out, models/text_readout.py)")
    p.add_argument("--no-text-calibration", action="store_true",
                   help="SGTT: the linear read-out without its calibration (prompts' pooled text as read)")
    p.add_argument("--overwrite", action="store_true", help="replace what --out already holds")
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    with cli_errors("amm-export", args.debug):
        out = export_bundle(args.checkpoint, args.out, args.config, use_ema=not args.no_ema,
                            overwrite=args.overwrite, text_readout=not args.raw_text_head,
                            text_calibration=not args.no_text_calibration)
    print(f"bundle written to {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
