#!/bin/bash
# Multi-node DDP training. One task per GPU; Lightning reads ranks from the SLURM environment.
#   sbatch slurm/train.sbatch experiment=vae_curriculum [more hydra overrides]
# Adjust nodes/GPUs/partition to your cluster; 32 GPUs = 4 nodes x 8 as in the paper.
#
# Nothing is lost when the job ends early:
# - 120 s before the time limit Slurm sends SIGUSR1; Lightning writes <run>/hpc_ckpt_N.ckpt and
#   requeues the job (scontrol requeue). The requeued job has the same SLURM_JOB_ID, so the same
#   run folder, and `ckpt_path=last` resumes from the checkpoint with the highest step
#   (hpc_ckpt_* or checkpoints/*.ckpt; unreadable ones are skipped and named in the log).
# - SIGTERM (scancel, preemption): checkpoints/interrupted.ckpt is saved, exit status 143.
# - Checkpoints are written next to their target and renamed: a kill mid-save never leaves a
#   partial last.ckpt. metrics.csv continues; wandb continues the same run (id in <run>/logger_run_id).
#SBATCH --job-name=amm-train
#SBATCH --nodes=4
#SBATCH --ntasks-per-node=8
#SBATCH --gpus-per-node=8
#SBATCH --cpus-per-task=8
#SBATCH --mem=0
#SBATCH --time=72:00:00
#SBATCH --signal=SIGUSR1@120
#SBATCH --requeue
#SBATCH --open-mode=append
#SBATCH --output=slurm-%x-%j.out

set -euo pipefail
cd "${SLURM_SUBMIT_DIR}"
source "${AMM_VENV:-.venv}/bin/activate"

export AMM_DATA_DIR="${AMM_DATA_DIR:?set AMM_DATA_DIR to the shard root}"
export AMM_RUNS_DIR="${AMM_RUNS_DIR:-$PWD/runs}"
export WANDB_MODE="${WANDB_MODE:-offline}"
export OMP_NUM_THREADS="${SLURM_CPUS_PER_TASK}"

# A fixed run folder per job id: after a requeue the same folder is used and training resumes.
RUN_DIR="${AMM_RUNS_DIR}/slurm/${SLURM_JOB_ID}"
echo "[train.sbatch] job ${SLURM_JOB_ID} restart ${SLURM_RESTART_COUNT:-0} -> ${RUN_DIR}"

# --kill-on-bad-exit: one failed rank ends the step, so no rank waits in a collective forever
srun --kill-on-bad-exit=1 python -m amm_lightning.train trainer=ddp \
  trainer.num_nodes="${SLURM_NNODES}" trainer.devices="${SLURM_NTASKS_PER_NODE}" \
  data.num_workers="${SLURM_CPUS_PER_TASK}" \
  hydra.run.dir="${RUN_DIR}" ckpt_path=last logger=many "$@"
