# Fully sharded data parallel for models that outgrow one GPU's memory.
defaults:
  - default
accelerator: gpu
devices: ${oc.decode:${oc.env:SLURM_NTASKS_PER_NODE,auto}}
num_nodes: ${oc.decode:${oc.env:SLURM_NNODES,1}}
precision: bf16-mixed
strategy:
  _target_: lightning.pytorch.strategies.FSDPStrategy
  sharding_strategy: FULL_SHARD
  state_dict_type: full
  activation_checkpointing_policy: null
