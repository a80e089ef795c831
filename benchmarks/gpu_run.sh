#!/usr/bin/env bash
# The GPU run in one call (issue 31): the machine, the fused CUDA loop against the jax.vmap loop
# (float32 and float64), the CUDA tests, MJX at the same batches, and the batched gradient (XLA, plain
# and jax.checkpoint; the fused reverse mode is generated C for the CPU). Each part gets what is left of
# a deadline, so the call ends inside its limit and what ran is kept.
#
#   benchmarks/gpu_run.sh OUTDIR [SECONDS]      (default 560 s in all; GRAD_BATCH, GRAD_DTYPES)
#
# Writes OUTDIR/env.txt, OUTDIR/run.log and one results.json per part (fused/, mjx/, grad/).
set -u
out=${1:?usage: benchmarks/gpu_run.sh OUTDIR [SECONDS]}
budget=${2:-560}
mkdir -p "$out"
export PYTHONUNBUFFERED=1
log="$out/run.log"
source "$(dirname "$0")/deadline.sh"
{
    date -u
    nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.max.sm --format=csv
    nvcc --version | tail -2
    python3 -c "import jax, jaxlib, numpy; print('jax', jax.__version__, 'jaxlib', jaxlib.__version__, 'numpy', numpy.__version__, jax.devices())"
    python3 -c "import mujoco; from mujoco import mjx; print('mujoco', mujoco.__version__)"
    nproc; grep -m1 "model name" /proc/cpuinfo
    echo "commit ${FCCBF_COMMIT:-unknown}"
} >"$out/env.txt" 2>&1
cat "$out/env.txt"

# 1. the fused loop first, on a cold build cache, so that its compile time includes the nvcc build
part fused 60 python3 -m benchmarks --only fused --dtypes float32,float64 --reps 1 \
    --fused-batches 4096,65536,262144 --fused-ref-max-batch 4096 --out "$out/fused"
# 2. the CUDA tests (the kernel through XLA's FFI against the vmap loop, float64 and float32)
part tests 30 python3 -m pytest -q -p no:xdist -o addopts="" tests/test_fused_cuda.py
# 3. MJX with the same controller, at the fused loop's batches
part mjx 60 python3 -m benchmarks --only mjx --reps 1 --mjx-batches 4096,65536 --out "$out/mjx"
# 4. the batched gradient of the tuning loss at a tuner's batch
part grad 60 python3 -m benchmarks --only fused-grad --dtypes "${GRAD_DTYPES:-float32}" --reps 2 \
    --fused-grad-batch "${GRAD_BATCH:-1024}" --out "$out/grad"
rm -f "$out"/*/results.md
echo "== done after $(( budget - $(left) )) s" | tee -a "$log"
