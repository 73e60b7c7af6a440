#!/bin/bash
# Multi-node DDP training. One task per GPU; Lightning reads ranks from the SLURM environment.
#   sbatch slurm/train.sbatch +experiment=vae_curriculum [more hydra overrides]
# Adjust nodes/GPUs/partition to your cluster; 32 GPUs = 4 nodes x 8 as in the paper.
#SBATCH --job-name=amm-train
#SBATCH --nodes=4
#SBATCH --ntasks-per-node=8
#SBATCH --gpus-per-node=8
#SBATCH --cpus-per-task=8
#SBATCH --mem=0
#SBATCH --time=72:00:00
#SBATCH --signal=SIGUSR1@120
#SBATCH --requeue
#SBATCH --output=slurm-%x-%j.out

set -euo pipefail
cd "${SLURM_SUBMIT_DIR}"
source "${AMM_VENV:-.venv}/bin/activate"

export AMM_DATA_DIR="${AMM_DATA_DIR:?set AMM_DATA_DIR to the shard root}"
export AMM_RUNS_DIR="${AMM_RUNS_DIR:-$PWD/runs}"
export WANDB_MODE="${WANDB_MODE:-offline}"
export OMP_NUM_THREADS="${SLURM_CPUS_PER_TASK}"

# A fixed run folder per job id: after a requeue (SIGUSR1 -> Lightning saves and requeues)
# the same folder is used and training resumes from its last checkpoint.
RUN_DIR="${AMM_RUNS_DIR}/slurm/${SLURM_JOB_ID}"

srun python -m amm_lightning.train trainer=ddp \
  trainer.num_nodes="${SLURM_NNODES}" trainer.devices="${SLURM_NTASKS_PER_NODE}" \
  data.num_workers="${SLURM_CPUS_PER_TASK}" \
  hydra.run.dir="${RUN_DIR}" ckpt_path=last logger=many "$@"
