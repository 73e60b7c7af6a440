#!/usr/bin/env bash
# One unattended GPU check from a fresh clone on a bare GPU machine, one table at the end:
#
#   git clone <repo> amm_lightning && cd amm_lightning && bash bench/gpu_check.sh
#
# 1. `make venv` with a CUDA torch wheel, into .venv-cuda (VENV overrides; skipped when .venv
#    already has a CUDA torch: a CPU torch there would satisfy pip's torch==2.13.0 and stay);
#    TORCH overrides the wheel, e.g. TORCH="torch==2.13.0 --index-url https://download.pytorch.org/whl/cu126"
# 2. the tests marked gpu (pytest -m gpu; they are skipped on machines without CUDA)
# 3. bench/gpu_check.py --device cuda: VAE train steps (fp32 / bf16, 4,096 / 8,192 vertices),
#    FlexAttention PLTA forward + backward against the dense formula, base-SGTT sampling of
#    16 / 32 / 64 frames, a 50,000-vertex VAE forward.
# Budget: under 5 minutes on one GPU once the venv exists (each stage has its own timeout:
# GPU_TEST_TIMEOUT, GPU_BENCH_TIMEOUT seconds). Exit status: 0 when every stage passed.
set -uo pipefail
cd "$(dirname "$0")/.."
LOGS=${LOGS:-runs/gpu_check}
mkdir -p "$LOGS"
if [ -z "${VENV:-}" ]; then
  VENV=.venv-cuda
  .venv/bin/python -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 1)" 2>/dev/null && VENV=.venv
fi
PY="$VENV/bin/python"
TORCH=${TORCH:-"torch==2.13.0 --index-url https://download.pytorch.org/whl/cu128"}
GPU_TEST_TIMEOUT=${GPU_TEST_TIMEOUT:-150}
GPU_BENCH_TIMEOUT=${GPU_BENCH_TIMEOUT:-180}
status=0

has_cuda() { [ -x "$PY" ] && "$PY" -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 1)" 2>/dev/null; }

if ! has_cuda; then
  echo "[gpu_check] make venv TORCH=\"$TORCH\""
  make venv VENV="$VENV" TORCH="$TORCH" || { echo "[gpu_check] make venv failed"; exit 2; }
  has_cuda || { echo "[gpu_check] $PY has no CUDA torch (torch.cuda.is_available() is False); set TORCH"; exit 2; }
fi
"$PY" -c "import torch; print('[gpu_check] torch', torch.__version__, 'CUDA', torch.version.cuda, torch.cuda.get_device_name())"

echo "[gpu_check] pytest -m gpu (timeout ${GPU_TEST_TIMEOUT} s)"
start=$(date +%s)
timeout "$GPU_TEST_TIMEOUT" "$PY" -m pytest -q -m gpu -p no:cacheprovider tests > "$LOGS/gpu_tests.log" 2>&1
tests_rc=$?
[ $tests_rc -eq 0 ] || status=1
tests_s=$(( $(date +%s) - start ))

echo "[gpu_check] bench/gpu_check.py --device cuda (timeout ${GPU_BENCH_TIMEOUT} s)"
timeout "$GPU_BENCH_TIMEOUT" "$PY" bench/gpu_check.py --device cuda | tee "$LOGS/gpu_bench.log"
rc=${PIPESTATUS[0]}
[ $rc -eq 0 ] || status=1

echo
echo "== gpu_check summary =="
printf '%-12s | %-30s | %-28s | %s\n' "gpu tests" "pytest -m gpu, rc $tests_rc" "$(tail -n 1 "$LOGS/gpu_tests.log")" "[${tests_s} s]"
sed -n '/^vae step\|^plta flex\|^sgtt sample\|^50K forward/p' "$LOGS/gpu_bench.log"
[ "$tests_rc" -eq 124 ] && echo "pytest -m gpu hit its ${GPU_TEST_TIMEOUT} s timeout"
[ "$rc" -eq 124 ] && echo "bench/gpu_check.py hit its ${GPU_BENCH_TIMEOUT} s timeout"
echo "logs: $LOGS/gpu_tests.log $LOGS/gpu_bench.log; exit $status"
exit $status
