#!/usr/bin/env bash
# The upper end of the JAX range, checked where it is installed (the GPU machine's image: jax 0.11.2,
# Python 3.12): `fccbf-jax reproduce` twice on its CPU (the summary against the committed one, the second
# run's time), the engine tests and the CUDA tests on its GPU, and the default suite on its CPU. Each part
# gets what is left of a deadline, so the call ends inside its limit and what ran is kept.
#
#   benchmarks/upper_jax_check.sh OUTDIR [SECONDS]      (default 540 s in all; WORKERS, default 8;
#                                                        PARTS, default 'reproduce gpu-tests cpu-suite')
#
# Writes OUTDIR/env.txt and OUTDIR/check.log.
set -u
out=${1:?usage: benchmarks/upper_jax_check.sh OUTDIR [SECONDS]}
budget=${2:-540}
mkdir -p "$out"
export PYTHONUNBUFFERED=1
log="$out/check.log"
PART_FILTER=${PARTS:-reproduce gpu-tests cpu-suite}
source "$(dirname "$0")/deadline.sh"
{
    date -u
    nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv 2>/dev/null
    python3 -c "import sys, jax, jaxlib, numpy, optax; print('python', sys.version.split()[0], 'jax', jax.__version__, 'jaxlib', jaxlib.__version__, 'numpy', numpy.__version__, 'optax', optax.__version__, jax.devices())"
    python3 -c "import mujoco; print('mujoco', mujoco.__version__)"
    nproc; grep -m1 "model name" /proc/cpuinfo
    find /usr/local /opt /usr/bin -maxdepth 4 -name nvcc -type f 2>/dev/null | head -3
    echo "nvcc: $(command -v nvcc || echo 'not on PATH'); $(ls /usr/local/cuda*/bin/nvcc 2>/dev/null | tr '\n' ' ')"
    python3 -c "from fccbf_jax.jaxc import cuda; print('fccbf_jax.jaxc.cuda: nvcc', cuda.nvcc_path(), 'available', cuda.available())"
    echo "commit ${FCCBF_COMMIT:-unknown}"
} >"$out/env.txt" 2>&1
cat "$out/env.txt"
export FCCBF_CACHE_DIR="$out/cache"
repro() {   # the main command twice on the CPU, timed; the summary against the committed one
    for n in 1 2; do
        local t0; t0=$(date +%s.%N)
        JAX_PLATFORMS=cpu python3 -m fccbf_jax.apps.cli reproduce --out "$out/repro$n" --force || return 1
        echo "reproduce run $n: $(python3 -c "print(round($(date +%s.%N) - $t0, 1))") s"
    done
    cmp "$out/repro1/summary.json" benchmarks/results/reproduce_simulation_summary.json \
        && echo "summary.json: byte for byte the committed one" \
        || python3 - "$out/repro1/summary.json" <<'EOF'
import json, sys
a = json.load(open(sys.argv[1])); b = json.load(open("benchmarks/results/reproduce_simulation_summary.json"))
def walk(x, y, p=""):
    if isinstance(x, dict):
        for k in x: walk(x[k], y.get(k), f"{p}/{k}")
    elif isinstance(x, float) and isinstance(y, float):
        if x != y: print(f"{p}: {x!r} vs {y!r} (rel {abs(x - y) / max(abs(y), 1e-300):.2e})")
    elif x != y: print(f"{p}: {x!r} vs {y!r}")
walk(a, b)
EOF
}
export out; export -f repro
part reproduce 60 bash -c repro
part gpu-tests 30 python3 -m pytest -q -p no:xdist -o addopts="" tests/test_engine.py tests/test_fused_cuda.py
part cpu-suite 60 env JAX_PLATFORMS=cpu python3 -m pytest -q -o addopts="" -n "${WORKERS:-8}" \
    --dist loadfile -m "not extended" -rfs
for f in summary metrics; do cp "$out/repro1/$f.json" "$out/repro_$f.json" 2>/dev/null; done
rm -rf "$out/cache" "$out"/repro1 "$out"/repro2
echo "== done after $(( budget - $(left) )) s" | tee -a "$log"
