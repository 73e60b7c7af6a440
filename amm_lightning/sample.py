"""Sampling entry point: static mesh + prompt -> animated GLB.

Text-to-animation sampling needs the SGTT rectified-flow generator, which is not in this
package yet; the command says so instead of producing something that only looks right.
"""

from __future__ import annotations

import argparse


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description="static mesh + prompt -> animated GLB (needs SGTT)")
    p.add_argument("mesh")
    p.add_argument("prompt")
    p.add_argument("--bundle", required=False)
    p.parse_args(argv)
    raise NotImplementedError(
        "amm-sample needs the SGTT generator (text-conditioned rectified flow over the VAE "
        "latents), which is not implemented yet. Train and export DyMeshVAE-Flex with "
        "`python -m amm_lightning.train +experiment=vae_64f export=true` in the meantime.")


if __name__ == "__main__":
    main()
