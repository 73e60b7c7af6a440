#!/bin/bash
# Prepare a large corpus in parallel: each array task stages a slice of the sources
# (read + process into OUT/_work, resumable), then one dependent job assembles shards.
#
#   sbatch --array=0-63 slurm/prep_array.sbatch /data/raw /data/shards
#   sbatch --dependency=afterok:<array job id> --export=ALL,ASSEMBLE=1 slurm/prep_array.sbatch /data/raw /data/shards
#
# Logs: Slurm opens the --output file before this script runs, so the log cannot go
# into a folder the script would create. It goes to the folder you submit from, which
# always exists: amm-prep-<job id>.out (one per array task). To collect logs in a
# folder, create it first and override on the command line:
#   mkdir -p logs && sbatch --output=logs/%x-%j.out --array=0-63 slurm/prep_array.sbatch IN OUT
# stdout is a file, not a terminal, so data_prep prints plain progress lines: every 50
# staged sources or 30 s (change with PREP_ARGS="--progress-every N --progress-seconds S"),
# one line per subset written, then the summary.
#
# Re-submitting after a failure only redoes unfinished sources. Extra prep options go
# in PREP_ARGS (e.g. PREP_ARGS="--reverse --float16"); they must be the same for every
# task and for the assembling job. Array tasks share OUT (they hold its lock shared);
# the assembling job holds it alone, so it waits for slices still running, and a
# second assembling run into the same OUT waits for the first.
#SBATCH --job-name=amm-prep
#SBATCH --cpus-per-task=8
#SBATCH --mem=32G
#SBATCH --time=04:00:00
#SBATCH --output=%x-%j.out

set -euo pipefail
INPUT=${1:?usage: prep_array.sbatch INPUT_DIR OUT_DIR}
OUT=${2:?usage: prep_array.sbatch INPUT_DIR OUT_DIR}
if [[ -n "${VENV:-}" ]]; then source "$VENV/bin/activate"; fi
echo "amm-prep: job ${SLURM_JOB_ID:-local} task ${SLURM_ARRAY_TASK_ID:-assemble} on $(hostname) at $(date -u +%FT%TZ)"

if [[ "${ASSEMBLE:-0}" == "1" ]]; then
  python -m data_prep "$INPUT" --out "$OUT" -j "${SLURM_CPUS_PER_TASK:-1}" ${PREP_ARGS:-}
else
  python -m data_prep "$INPUT" --out "$OUT" -j "${SLURM_CPUS_PER_TASK:-1}" \
    --task-index "${SLURM_ARRAY_TASK_ID:?run as an array job}" \
    --num-tasks "${SLURM_ARRAY_TASK_COUNT:?run as an array job}" ${PREP_ARGS:-}
fi
