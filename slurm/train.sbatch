#!/bin/bash
# DDP training on N nodes x G GPUs, one task per GPU. N and G come from the allocation
# (SLURM_NNODES; SLURM_GPUS_ON_NODE, else SLURM_GPUS_PER_NODE, else SLURM_NTASKS_PER_NODE), so
# the same script runs any shape; the #SBATCH lines below are only the default (the paper's 4 x 8):
#   sbatch slurm/train.sbatch +experiment=vae_curriculum                        # 4 nodes x 8 GPUs
#   sbatch --nodes=2 slurm/train.sbatch +experiment=vae_curriculum              # 2 x 8
#   sbatch --nodes=1 --gpus-per-node=4 --ntasks-per-node=4 slurm/train.sbatch +experiment=vae_16f   # 1 x 4
# data.batch_size is per GPU; the lr is scaled by sqrt(N x G / 32) for the paper-size
# experiments (callbacks.lr_scaling, README "Cluster").
# Data: AMM_DATA_DIR=<shard root> in the environment, or data.data_dir=DIR among the overrides.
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
die() { echo "train.sbatch: error: $*" >&2; exit 2; }
cd "${SLURM_SUBMIT_DIR:?not inside a Slurm job (submit with sbatch)}"
source "${AMM_VENV:-.venv}/bin/activate"

if [[ -z "${AMM_DATA_DIR:-}" ]] && ! printf '%s\n' "$@" | grep -qE '^(data|paths)\.data_dir='; then
  die "no data: set AMM_DATA_DIR to the shard root, or pass data.data_dir=DIR"
fi
export AMM_RUNS_DIR="${AMM_RUNS_DIR:-$PWD/runs}"
export WANDB_MODE="${WANDB_MODE:-offline}"
export OMP_NUM_THREADS="${SLURM_CPUS_PER_TASK:-1}"

# The allocation's shape: N nodes, G GPUs on each (one training process per GPU).
NODES="${SLURM_NNODES:?SLURM_NNODES is not set}"
GPUS="${SLURM_GPUS_ON_NODE:-${SLURM_GPUS_PER_NODE:-${SLURM_NTASKS_PER_NODE:-}}}"
GPUS="${GPUS##*:}"    # --gpus-per-node=a100:4 -> 4
GPUS="${GPUS%%(*}"    # SLURM_NTASKS_PER_NODE may read 8(x4)
[[ "${GPUS}" =~ ^[1-9][0-9]*$ ]] || die "cannot tell the GPUs per node (SLURM_GPUS_ON_NODE, SLURM_GPUS_PER_NODE, SLURM_NTASKS_PER_NODE unset or '${GPUS}'): submit with --gpus-per-node=G"
TASKS=$((NODES * GPUS))

# A fixed run folder per job id: after a requeue the same folder is used and training resumes.
RUN_DIR="${AMM_RUNS_DIR}/slurm/${SLURM_JOB_ID}"
echo "[train.sbatch] job ${SLURM_JOB_ID} restart ${SLURM_RESTART_COUNT:-0}: ${NODES} nodes x ${GPUS} GPUs -> ${RUN_DIR}"

# --kill-on-bad-exit: one failed rank ends the step, so no rank waits in a collective forever
srun --kill-on-bad-exit=1 --nodes="${NODES}" --ntasks-per-node="${GPUS}" --ntasks="${TASKS}" \
  python -m amm_lightning.train trainer=ddp \
  trainer.num_nodes="${NODES}" trainer.devices="${GPUS}" \
  data.num_workers="${SLURM_CPUS_PER_TASK:-4}" \
  hydra.run.dir="${RUN_DIR}" ckpt_path=last logger=many "$@"
