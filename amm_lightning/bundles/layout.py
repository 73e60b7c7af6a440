"""The bundle folder layout: the file names every writer and reader of bundles uses."""

BUNDLE_FORMAT_VERSION = 2
WEIGHTS_NAME = "model.safetensors"
CONFIG_NAME = "config.json"
LATENT_STATS_NAME = "latent_stats.json"
LATENT_STATS_WEIGHTS_NAME = "latent_stats.safetensors"
# every file a bundle loader reads (load_bundle): the first two must exist; bundle_hash covers them
BUNDLE_FILES = (WEIGHTS_NAME, CONFIG_NAME, LATENT_STATS_NAME, LATENT_STATS_WEIGHTS_NAME)
