"""Everything about bundles, in one package: what `amm-export` writes, what `amm-eval`,
`amm-ladder`, `amm-benchmark`, sampling, latent encoding and SGTT training read.

A bundle is something people download and share, so loading one must never run code that
the bundle chose. The rules:

- The network is named by an exact class name looked up in ``NETWORK_REGISTRY`` (a fixed
  table filled by this package); no dotted name is ever imported or resolved, no nested
  object is ever instantiated.
- Every constructor keyword must be a field of the network's config dataclass (or a
  parameter of its constructor, for a network without one) and a plain JSON
  value (null, bool, int, float, str, list, dict) of the type its annotation allows;
  unknown names, Hydra keys (``_target_``, ``_args_``, ``_partial_``, ...) anywhere in the
  file, non-finite floats and deep nesting are refused.
- Weights are read only as safetensors, after checking the 8-byte header length against
  the file size and every tensor's byte range; a pickle (or anything else) is refused and
  never handed to ``torch.load``. Tensor names, shapes and dtypes must match the network,
  which is first built on the meta device and compared with the header (a config that does
  not fit its weights allocates nothing).

Every refusal is a ``BundleError`` with a one-line message naming the file and the problem;
the CLIs print it and exit with status 2 (``cli_errors``).

Layout (format_version 2)::

    config.json        {"format_version": 2,
                        "net": {"class": "DyMeshVAEFlex", "kwargs": {"preset": "tiny", ...}},
                        "ema": bool, "global_step": int, "source_checkpoint": str, ...}
    model.safetensors  the network's state_dict
    latent_stats.json  (+ latent_stats.safetensors) per-channel latent statistics, optional

format_version 1 bundles (``"net": {"_target_": "amm_lightning.models.dymesh_vae.DyMeshVAEFlex",
kwargs...}``) still load: the top-level ``_target_`` is compared as a whole string against a
fixed table of the names this package used to write (``LEGACY_TARGETS``), never imported.

Registering a network is one line: ``register_network("SGTT", SGTT)`` (allowed keywords and
types come from the network's config dataclass, ``cls.config_class``, or for a network
without one from the constructor signature; pass ``kwarg_types`` to narrow or override).

The package (each name below is public; commands and the Lightning modules import from here):

- bundle.py      ``load_bundle``, ``read_bundle_config``, ``write_bundle_config``, ``Bundle``,
                 ``cli_errors``
- registry.py    ``register_network``, ``NETWORK_REGISTRY``, ``check_network_kwargs``,
                 ``parse_network_spec``, ``build_network``, ``network_name_for_target``,
                 ``annotation_kinds``
- jsonio.py      ``read_json``, ``check_plain_json``, ``json_kind``
- weights.py     ``check_safetensors_file``, ``read_safetensors``, ``load_weights_into``
- hashing.py     ``bundle_hash``, ``bundle_hash_matches``, ``legacy_bundle_hash``
- pairing.py     ``check_vae_pair`` (the one VAE<->SGTT hash check), ``check_latent_dims``, ``text_encoder_id``,
                 ``check_conditioning`` (checkpoint vs configured VAE / text encoder),
                 ``VAEPairError``, ``ConditioningMismatchError``
- frozen_vae.py  ``FrozenVAE``, ``load_frozen_vae``
- sgtt.py        ``SGTTBundle``, ``load_sgtt_bundle``, ``complete_sgtt_bundle``
- also here: ``build_text_encoder_from_config`` (models/text_encoder.py), ``select_modelled``
  (modules/latent_stats.py), kept there so that sampling builds them without Lightning
- sampling.py    ``load_sampling_bundle`` (SGTT + VAE + statistics + text encoder, checked)
- checkpoint.py  ``read_checkpoint``, ``CheckpointError`` (the only checkpoint reader)
- export.py      ``export_bundle`` (checkpoint -> bundle), ``check_export_target``
"""

from amm_lightning.bundles.bundle import (Bundle, cli_errors, load_bundle, read_bundle_config,
                                          write_bundle_config)
from amm_lightning.bundles.checkpoint import CheckpointError, read_checkpoint
from amm_lightning.bundles.errors import BundleError, WrongNetworkError
from amm_lightning.bundles.export import (RUN_CONFIG_NAME, check_export_target, export_bundle,
                                          find_run_config, read_net_config)
from amm_lightning.bundles.frozen_vae import FrozenVAE, load_frozen_vae
from amm_lightning.bundles.hashing import BUNDLE_HASH_FILES, bundle_hash, bundle_hash_matches, legacy_bundle_hash
from amm_lightning.bundles.jsonio import check_plain_json, json_kind, read_json
from amm_lightning.bundles.layout import (BUNDLE_FILES, BUNDLE_FORMAT_VERSION, CONFIG_NAME, LATENT_STATS_NAME,
                                          LATENT_STATS_WEIGHTS_NAME, WEIGHTS_NAME)
from amm_lightning.bundles.pairing import (ConditioningMismatchError, VAEPairError, check_conditioning,
                                           check_latent_dims, check_vae_pair, text_encoder_id)
from amm_lightning.bundles.registry import (LEGACY_TARGETS, NETWORK_REGISTRY, NetworkSpec, annotation_kinds,
                                            build_network, check_network_kwargs, network_name_for_target,
                                            parse_network_spec, register_network)
from amm_lightning.bundles.sampling import load_sampling_bundle
from amm_lightning.bundles.sgtt import (SGTT_STATS_NAME, SGTT_VAE_FOLDER, SGTTBundle, complete_sgtt_bundle,
                                        file_sha256, load_sgtt_bundle)
from amm_lightning.bundles.weights import check_safetensors_file, load_weights_into, read_safetensors
from amm_lightning.models.text_encoder import build_text_encoder_from_config
from amm_lightning.modules.latent_stats import select_modelled

__all__ = [
    # folders: load / read / write
    "Bundle", "load_bundle", "read_bundle_config", "write_bundle_config", "cli_errors", "BundleError",
    "WrongNetworkError",
    "BUNDLE_FORMAT_VERSION", "CONFIG_NAME", "WEIGHTS_NAME", "LATENT_STATS_NAME", "LATENT_STATS_WEIGHTS_NAME",
    "BUNDLE_FILES",
    # the networks a bundle may build
    "NETWORK_REGISTRY", "NetworkSpec", "LEGACY_TARGETS", "register_network", "check_network_kwargs",
    "parse_network_spec", "build_network", "network_name_for_target", "annotation_kinds",
    # strict JSON and checked safetensors
    "read_json", "check_plain_json", "json_kind", "check_safetensors_file", "read_safetensors",
    "load_weights_into",
    # hash and pairing
    "bundle_hash", "bundle_hash_matches", "legacy_bundle_hash", "BUNDLE_HASH_FILES",
    "check_vae_pair", "check_latent_dims", "check_conditioning", "VAEPairError", "ConditioningMismatchError",
    # frozen VAE, text encoders, SGTT bundles, sampling
    "FrozenVAE", "load_frozen_vae", "build_text_encoder_from_config", "text_encoder_id",
    "SGTTBundle", "load_sgtt_bundle", "complete_sgtt_bundle", "select_modelled", "file_sha256",
    "SGTT_STATS_NAME", "SGTT_VAE_FOLDER", "load_sampling_bundle",
    # checkpoints and export
    "read_checkpoint", "CheckpointError", "export_bundle", "check_export_target", "find_run_config",
    "read_net_config", "RUN_CONFIG_NAME",
]
