"""A quick GPU check of the fused Pallas closed loop (float32): does it lower, how long Triton takes to
compile it, whether it agrees with the ``jax.vmap`` loop, and its speed at a small and a full size.

    python benchmarks/fused_smoke.py              # on the GPU machine; one line per size

It stops at the first size that fails. What it printed on an H200 (jax 0.11.2) is in
``benchmarks/results/gpu_h200_fused_smoke.log``. The full comparison (MJX, float64, larger batches) is
``python -m benchmarks --only fused,mjx``.
"""

import os
import sys
import time
import traceback

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import fccbf_jax as fj  # noqa: E402
from fccbf_jax.sim.fused import monte_carlo_summary  # noqa: E402
from fccbf_jax.sim.plant import AnalyticPlant  # noqa: E402
from fccbf_jax.sim.rollout import loop_init, loop_step  # noqa: E402

SIZES = ((20, 256), (3000, 4096))   # (steps, batch)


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


def main():
    print("jax", jax.__version__, jax.devices(), flush=True)
    dtype = jnp.float32
    make_loop = make_loop_factory(dtype)
    for steps, batch in SIZES:
        ks = jnp.asarray(np.random.default_rng(0).uniform(100, 2000, batch), dtype)
        fused = jax.jit(lambda ks, steps=steps: monte_carlo_summary(make_loop, ks, steps, fused=True, block=128,
                                                                    backend="pallas"))
        ref = jax.jit(lambda ks, steps=steps: monte_carlo_summary(make_loop, ks, steps, fused=False))
        try:
            t = time.perf_counter()
            compiled = fused.lower(ks).compile()
            compile_s = time.perf_counter() - t
            got = jax.block_until_ready(compiled(ks))
            sec = _timed(compiled, ks)
            want = jax.block_until_ready(ref(ks))
            ref_sec = _timed(ref, ks)
        except Exception as exc:  # a lowering Triton lacks, out of memory: report and stop
            traceback.print_exc()
            print(f"FAILED steps {steps} batch {batch}: {type(exc).__name__}: {str(exc)[:2000]}", flush=True)
            return 1
        diff = np.max(np.abs(np.asarray(got.peak_force) - np.asarray(want.peak_force)))
        same = np.array_equal(np.asarray(got.status), np.asarray(want.status))
        print(f"steps {steps} batch {batch}: compile {compile_s:.1f} s, fused {batch * steps / sec:.3g} steps/s, "
              f"vmap {batch * steps / ref_sec:.3g}, peak diff {diff:.3g}, status equal {same}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
