# Roots, each overridable by an environment variable. data_dir is the data root the default
# data folders sit under: the demo's shards in <data_dir>/demo, its latents in
# <data_dir>/latents/demo; the cluster configs read DM_8192v_* right in it (AMM_DATA_DIR).
# Your own shard (or latent) folder itself: data.data_dir=DIR (README, own animations).
root_dir: ${oc.env:AMM_ROOT,${hydra:runtime.cwd}}
data_dir: ${oc.env:AMM_DATA_DIR,${paths.root_dir}/data}
log_dir: ${oc.env:AMM_RUNS_DIR,${paths.root_dir}/runs}
export_dir: ${oc.env:AMM_EXPORT_DIR,${paths.root_dir}/exports}
# this run's folder (checkpoints, logs, resolved config)
output_dir: ${hydra:runtime.output_dir}
