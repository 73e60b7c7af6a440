# Multi-GPU / multi-node DDP. Under SLURM, launch one task per GPU with srun
# (slurm/train.sbatch); Lightning reads the ranks from the SLURM environment.
defaults:
  - default
accelerator: gpu
devices: ${oc.decode:${oc.env:SLURM_NTASKS_PER_NODE,auto}}
num_nodes: ${oc.decode:${oc.env:SLURM_NNODES,1}}
precision: bf16-mixed
strategy:
  _target_: lightning.pytorch.strategies.DDPStrategy
  find_unused_parameters: false
  gradient_as_bucket_view: true
  static_graph: false
