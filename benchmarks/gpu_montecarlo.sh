#!/usr/bin/env bash
# The Monte Carlo's CUDA engine on a GPU (issue 32): the CUDA tests, `fccbf-jax montecarlo` with the
# default engine (auto: one generated CUDA kernel per chunk, the measures summed on the fly) at 1e5
# runs, and the same draws at 4096 runs through the kernel and through jax.vmap on the same GPU, compared
# run by run (benchmarks/compare_montecarlo.py). Noise-free: the kernel takes no per-sample input.
#
#   benchmarks/gpu_montecarlo.sh OUTDIR [N]      (default N = 100000)
set -u
out=${1:?usage: benchmarks/gpu_montecarlo.sh OUTDIR [N]}
n=${2:-100000}
mkdir -p "$out"
export PYTHONUNBUFFERED=1
{
    date -u
    nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
    nvcc --version | tail -1
    python3 -c "import jax, numpy; print('jax', jax.__version__, 'numpy', numpy.__version__, jax.devices())"
    echo "commit ${FCCBF_COMMIT:-unknown}"
} >"$out/env.txt" 2>&1
cat "$out/env.txt"
python3 -m pytest -q -p no:cacheprovider -n 0 tests/test_fused_cuda.py 2>&1 | tail -5 | tee "$out/cuda_tests.log"
C="--scenario experiment --controller fcscc --barrier robust --model-stiffness 450"
for run in "auto $n" "fused 4096" "vmap 4096"; do
    set -- $run
    /usr/bin/time -f "wall %e s, max RSS %M kB" python3 -m fccbf_jax montecarlo $C --engine "$1" --n "$2" \
        --out "$out/mc_$1_$2" > "$out/mc_$1_$2.log" 2>&1
    tail -12 "$out/mc_$1_$2.log"
done
python3 -m benchmarks.compare_montecarlo "$out/mc_fused_4096" "$out/mc_vmap_4096" --out "$out/compare.json"
python3 -m benchmarks.safety_runs record "$out/mc_auto_$n" "gpu_fcscc_robust_vi_$n" --compare "$out/compare.json"
cp benchmarks/results/safety/gpu_fcscc_robust_vi_$n.json "$out/"
