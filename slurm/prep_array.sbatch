#!/bin/bash
# Prepare a large corpus in parallel: each array task stages a slice of the sources
# (read + process into OUT/_work, resumable), then one dependent job assembles shards.
#
#   sbatch --array=0-63 slurm/prep_array.sbatch /data/raw /data/shards
#   sbatch --dependency=afterok:<array job id> --export=ALL,ASSEMBLE=1 slurm/prep_array.sbatch /data/raw /data/shards
#
# Re-submitting after a failure only redoes unfinished sources. Extra prep options go
# in PREP_ARGS (e.g. PREP_ARGS="--reverse --float16"); they must be the same for every
# task and for the assembling job.
#SBATCH --job-name=amm-prep
#SBATCH --cpus-per-task=8
#SBATCH --mem=32G
#SBATCH --time=04:00:00
#SBATCH --output=logs/prep_%A_%a.out

set -euo pipefail
INPUT=${1:?usage: prep_array.sbatch INPUT_DIR OUT_DIR}
OUT=${2:?usage: prep_array.sbatch INPUT_DIR OUT_DIR}
mkdir -p logs
if [[ -n "${VENV:-}" ]]; then source "$VENV/bin/activate"; fi

if [[ "${ASSEMBLE:-0}" == "1" ]]; then
  python -m data_prep "$INPUT" --out "$OUT" -j "${SLURM_CPUS_PER_TASK:-1}" -q ${PREP_ARGS:-}
else
  python -m data_prep "$INPUT" --out "$OUT" -j "${SLURM_CPUS_PER_TASK:-1}" -q \
    --task-index "${SLURM_ARRAY_TASK_ID:?run as an array job}" \
    --num-tasks "${SLURM_ARRAY_TASK_COUNT:?run as an array job}" ${PREP_ARGS:-}
fi
