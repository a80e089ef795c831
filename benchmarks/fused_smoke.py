"""A quick GPU check of the fused closed loop: does it build, how long its compile takes, whether it agrees
with the ``jax.vmap`` loop, and its speed at a few sizes, per dtype.

    python benchmarks/fused_smoke.py                         # on the GPU machine; one line per size
    python benchmarks/fused_smoke.py --backend pallas --dtypes float32 --sizes 20x256

The first compile of each dtype includes the kernel's build (nvcc for ``cuda``, Triton for ``pallas``);
the CUDA build is per dtype, not per size, and is cached on disk (``$TMPDIR/fccbf_jax_cuda``), so later
sizes compile in XLA's time only. It stops a dtype at the first size that fails. Logs of runs on the
device machine are in ``benchmarks/results/gpu_*_fused_smoke*.log``. The full comparison (MJX in the same
run) is ``python -m benchmarks --only fused,mjx``.
"""

import argparse
import os
import sys
import time
import traceback

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import fccbf_jax as fj  # noqa: E402
from fccbf_jax.jaxc.fused import monte_carlo_summary  # noqa: E402
from fccbf_jax.sim.plant import AnalyticPlant  # noqa: E402
from fccbf_jax.sim.rollout import loop_init, loop_step  # noqa: E402


def make_loop_factory(dtype=jnp.float32):
    sc = fj.paper_scenario("simulation", dtype=dtype)
    cfg, params = fj.CONTROLLERS["fcscc_ndob"], sc.params["fcscc_ndob"]

    def make_loop(k):
        contact = sc.plant.replace(stiffness=jnp.stack([0 * k, 0 * k, k]))
        plant = AnalyticPlant(robot=sc.robot, contact=contact, dt=jnp.asarray(sc.dt, k.dtype))
        c0 = loop_init(plant, params, cfg, sc.reference, sc.q0, sc.qd0)
        return c0, lambda c, i: loop_step(plant, params, fj.exact_belief(contact), cfg, sc.reference, c, i)

    return make_loop


def _timed(fn, *args):
    t = time.perf_counter()
    jax.block_until_ready(fn(*args))
    return time.perf_counter() - t


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--backend", choices=("cuda", "pallas", "c"), default=None,
                    help="fused backend (default: fused_scan's choice for this machine)")
    ap.add_argument("--dtypes", default="float32,float64")
    ap.add_argument("--sizes", default="20x256,3000x4096,3000x65536", help="comma list of STEPSxBATCH")
    ap.add_argument("--ref-max-batch", type=int, default=65536, help="largest batch also run through jax.vmap")
    args = ap.parse_args(argv)
    sizes = [tuple(int(v) for v in s.split("x")) for s in args.sizes.split(",") if s]
    print("jax", jax.__version__, jax.devices(), "backend", args.backend or "default", flush=True)
    peaks, failed = {}, 0
    for dtype_name in args.dtypes.split(","):
        dtype = getattr(jnp, dtype_name)
        make_loop = make_loop_factory(dtype)
        for steps, batch in sizes:
            ks = jnp.asarray(np.random.default_rng(0).uniform(100, 2000, batch), dtype)
            fused = jax.jit(lambda ks, steps=steps: monte_carlo_summary(make_loop, ks, steps, fused=True,
                                                                        backend=args.backend))
            ref = jax.jit(lambda ks, steps=steps: monte_carlo_summary(make_loop, ks, steps, fused=False))
            try:
                t = time.perf_counter()
                compiled = fused.lower(ks).compile()
                compile_s = time.perf_counter() - t
                got = jax.block_until_ready(compiled(ks))
                sec = _timed(compiled, ks)
                line = (f"{dtype_name} steps {steps} batch {batch}: compile {compile_s:.1f} s, fused "
                        f"{batch * steps / sec:.3g} steps/s ({sec:.4f} s)")
                peaks[(steps, batch, dtype_name)] = (np.asarray(got.peak_force),
                                                     (np.asarray(got.status) & fj.NONFINITE) != 0)
                if batch <= args.ref_max_batch:
                    t = time.perf_counter()
                    ref_c = ref.lower(ks).compile()
                    ref_compile = time.perf_counter() - t
                    want = jax.block_until_ready(ref_c(ks))
                    ref_sec = _timed(ref_c, ks)
                    ok = ((np.asarray(got.status) | np.asarray(want.status)) & fj.NONFINITE) == 0
                    diff = np.max(np.abs(np.asarray(got.peak_force) - np.asarray(want.peak_force))[ok]) \
                        if ok.any() else float("nan")
                    same = np.array_equal(np.asarray(got.status), np.asarray(want.status))
                    line += (f"; vmap {batch * steps / ref_sec:.3g} steps/s (compile {ref_compile:.1f} s), "
                             f"{ref_sec / sec:.1f}x; peak diff {diff:.3g} N over {int(ok.sum())} runs, "
                             f"status equal {same}")
                print(line, flush=True)
            except Exception as exc:  # a lowering the backend lacks, out of memory: report, next dtype
                traceback.print_exc()
                print(f"FAILED {dtype_name} steps {steps} batch {batch}: {type(exc).__name__}: {str(exc)[:2000]}",
                      flush=True)
                failed = 1
                break
    for (steps, batch, dn), (p32, d32) in peaks.items():
        if dn == "float32" and (steps, batch, "float64") in peaks:
            p64, d64 = peaks[(steps, batch, "float64")]
            ok = ~d32 & ~d64
            print(f"float32 vs float64, steps {steps} batch {batch}: peak force max |diff| "
                  f"{np.max(np.abs(p32 - p64)[ok]) if ok.any() else float('nan'):.3g} N over {int(ok.sum())} runs",
                  flush=True)
    return failed


if __name__ == "__main__":
    sys.exit(main())
