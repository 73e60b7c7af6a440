# Roots, each overridable by an environment variable (cluster: point AMM_DATA_DIR at shards).
root_dir: ${oc.env:AMM_ROOT,${hydra:runtime.cwd}}
data_dir: ${oc.env:AMM_DATA_DIR,${paths.root_dir}/data}
log_dir: ${oc.env:AMM_RUNS_DIR,${paths.root_dir}/runs}
export_dir: ${oc.env:AMM_EXPORT_DIR,${paths.root_dir}/exports}
# this run's folder (checkpoints, logs, resolved config)
output_dir: ${hydra:runtime.output_dir}
