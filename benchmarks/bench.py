"""``python -m benchmarks``: full closed loop (Puma 560, NDOB-FCSCC, 3000 steps
at 1 kHz) on whatever backend JAX has (CPU here, GPU on a GPU machine).

Reports, never asserts. Writes ``results.json`` and ``results.md`` to --out.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time

import jax

from .latency import bench_latency, bench_latency_limits, bench_paced, latency_markdown

TARGETS = {  # from issue 5; reported against, not asserted
    "single_steps_per_s_cpu": 1e5,
    "batched_steps_per_s_cpu": 2e6,
    "batched_steps_per_s_gpu_f32": 1e9,
    "grad_over_forward": 4.0,
    "compile_s": 10.0,
    "controller_p99_us_cpu": 50.0,
}


def _median_time(fn, reps):
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def commit_id() -> str:
    """The commit the benchmark runs at (``FCCBF_COMMIT`` where the tree is not a git checkout, as on the GPU
    machine), ``+changes`` where tracked code outside ``benchmarks/results`` differs from it."""
    if os.environ.get("FCCBF_COMMIT"):
        return os.environ["FCCBF_COMMIT"]
    import subprocess
    from pathlib import Path

    here = Path(__file__).parent
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=here,
                              timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", ":/",
                                ":(exclude,top)benchmarks/results"], capture_output=True,   # results are not code
                               text=True, cwd=here, timeout=10).stdout.strip()
        return (head or "unknown") + ("+changes" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def machine_info():
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            cpu = next(l.split(":", 1)[1].strip() for l in fh if l.startswith("model name"))
    except (OSError, StopIteration):
        pass
    dev = jax.devices()[0]
    info = {"cpu": cpu, "cores": os.cpu_count(), "backend": jax.default_backend(),
            "device": getattr(dev, "device_kind", str(dev)), "jax": jax.__version__,
            "python": platform.python_version()}
    try:
        import jaxlib

        info["jaxlib"] = jaxlib.__version__
    except ImportError:
        pass
    return info


def bench_dtype(dtype_name, batches, steps, reps, log):
    import jax.numpy as jnp
    import numpy as np

    import fccbf_jax as fj

    dtype = getattr(jnp, dtype_name)
    sc = fj.paper_scenario("simulation", dtype=dtype)
    cfg = fj.CONTROLLERS["fcscc_ndob"]
    params = sc.params["fcscc_ndob"]
    res = {"dtype": dtype_name}

    def one(k, p=params, remat=False):
        plant = sc.plant.replace(stiffness=jnp.stack([0 * k, 0 * k, k]))
        return fj.rollout(sc.robot, p, fj.exact_belief(plant), plant, sc.reference, sc.q0, sc.qd0,
                          config=cfg, steps=steps, remat=remat, engine="vmap")

    def summary(k):
        tr = one(k)
        return tr.force_normal.max(), tr.force_normal[-1], tr.status[-1]

    k0 = jnp.asarray(250.0, dtype)
    t = time.perf_counter()
    compiled = jax.jit(summary).lower(k0).compile()
    res["compile_s"] = time.perf_counter() - t
    res["single_s"] = _median_time(lambda: compiled(k0), reps)
    res["single_steps_per_s"] = steps / res["single_s"]
    log(f"[{dtype_name}] compile {res['compile_s']:.2f} s, single rollout {res['single_steps_per_s']:.3g} steps/s")

    res["batched"] = []
    batched = jax.jit(jax.vmap(summary))
    for b in batches:
        ks = jnp.asarray(np.random.default_rng(0).uniform(100, 2000, b), dtype)
        try:
            t = time.perf_counter()
            jax.block_until_ready(batched(ks))
            first = time.perf_counter() - t
            sec = _median_time(lambda: batched(ks), reps if b <= 256 else 1)
        except Exception as exc:  # out of memory etc.: report and stop growing
            res["batched"].append({"batch": b, "error": type(exc).__name__ + ": " + str(exc)[:200]})
            log(f"[{dtype_name}] batch {b}: {type(exc).__name__}")
            break
        peak, _, status = (np.asarray(x) for x in batched(ks))
        div = (status & fj.NONFINITE) != 0
        entry = {"batch": b, "seconds": sec, "first_call_s": first, "steps_per_s": b * steps / sec,
                 "divergent_runs": int(div.sum()),
                 "peak_force_max_N": float(np.max(peak[~div])) if (~div).any() else None}
        res["batched"].append(entry)
        log(f"[{dtype_name}] batch {b:6d}: {entry['steps_per_s']:.3g} steps/s ({sec:.3f} s; "
            f"{entry['divergent_runs']} runs flagged NONFINITE)")

    # value_and_grad through the rollout w.r.t. every gain, smooth projection
    smooth = params.replace(barrier=params.barrier.replace(smoothing=jnp.asarray(1e-2, dtype)))
    f_d, f_max = sc.force_desired, sc.force_max

    def loss(p, remat):
        tr = one(k0, p, remat)
        f = tr.force_normal
        over = jnp.maximum(f - f_max, 0.0)
        return jnp.mean(over**2) + jnp.mean(jnp.where(tr.time > 0.5, (f - f_d) ** 2, 0.0))

    fwd = jax.jit(lambda p: loss(p, False))
    jax.block_until_ready(fwd(smooth))
    t_fwd = _median_time(lambda: fwd(smooth), reps)
    for remat in (False, True):
        vg = jax.jit(jax.value_and_grad(lambda p: loss(p, remat)))
        comp = vg.lower(smooth).compile()
        mem = comp.memory_analysis()
        jax.block_until_ready(comp(smooth))
        t_vg = _median_time(lambda: comp(smooth), reps)
        key = "checkpoint" if remat else "plain"
        res[f"grad_{key}"] = {"value_and_grad_s": t_vg, "forward_s": t_fwd, "ratio": t_vg / t_fwd,
                              "temp_bytes": getattr(mem, "temp_size_in_bytes", None) if mem else None}
        log(f"[{dtype_name}] value_and_grad ({key}): {t_vg / t_fwd:.2f} x forward, "
            f"temp memory {res[f'grad_{key}']['temp_bytes'] or 0:.3g} B")
    return res


def bench_projection(n_inst, log):
    """Closed-form projection vs jaxopt's OSQP on the same random instances."""
    import numpy as np

    import fccbf_jax as fj

    rng = np.random.default_rng(0)
    a = rng.normal(size=(n_inst, 6, 6))
    w = a @ np.swapaxes(a, 1, 2) + 0.5 * np.eye(6)
    g = rng.normal(size=(n_inst, 6))
    u_d = rng.normal(size=(n_inst, 6))
    beta = np.einsum("ni,ni->n", g, u_d) + rng.normal(size=n_inst)  # about half active
    direction = np.linalg.solve(w, g[..., None])[..., 0]
    closed = jax.jit(jax.vmap(lambda u, gg, bb, dd: fj.project_halfspace(u, gg, bb, dd)[0]))
    out = {"instances": n_inst}
    jax.block_until_ready(closed(u_d, g, beta, direction))
    out["closed_form_us_per_instance"] = 1e6 * _median_time(lambda: closed(u_d, g, beta, direction), 5) / n_inst
    try:
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            import jaxopt
        solver = jaxopt.OSQP(tol=1e-8, maxiter=4000)
        qp = jax.jit(jax.vmap(lambda ww, u, gg, bb: solver.run(
            params_obj=(ww, -ww @ u), params_ineq=(gg[None, :], bb[None])).params.primal))
        jax.block_until_ready(qp(w, u_d, g, beta))
        out["osqp_us_per_instance"] = 1e6 * _median_time(lambda: qp(w, u_d, g, beta), 3) / n_inst
        diff = np.abs(np.asarray(qp(w, u_d, g, beta)) - np.asarray(closed(u_d, g, beta, direction)))
        out["max_abs_difference"] = float(diff.max())
        out["speedup"] = out["osqp_us_per_instance"] / out["closed_form_us_per_instance"]
    except ImportError:
        out["osqp"] = "jaxopt not installed"
    log(f"projection: closed form {out['closed_form_us_per_instance']:.3g} us, OSQP "
        f"{out.get('osqp_us_per_instance', float('nan')):.3g} us per instance, max diff {out.get('max_abs_difference')}")
    return out


def bench_baseline(steps, log):
    try:
        from .numpy_baseline import run_numpy_mujoco
        import fccbf_jax as fj

        sc = fj.paper_scenario("simulation")
        rate, peak = run_numpy_mujoco(sc, steps=steps)
    except ImportError as exc:
        log(f"baseline MuJoCo C + NumPy: not run ({exc})")
        return {"error": f"not run: {exc}"}
    log(f"baseline MuJoCo C + NumPy controller + quadprog: {rate:.3g} steps/s (peak force {peak:.3f} N)")
    return {"steps_per_s": rate, "peak_force_N": peak}


def bench_mjx(batches, steps, log):
    """Baseline (ii): the MJX plant (Puma MJCF, spring contact) with the same
    NDOB-FCSCC controller, vmapped over stiffness (float64)."""
    try:
        import jax.numpy as jnp
        import numpy as np

        import fccbf_jax as fj
        from fccbf_jax.sim.mjx_plant import load_mjcf, mjx_rollout
        from fccbf_jax.apps.mjx_scenarios import puma_mjx
    except ImportError as exc:
        log(f"baseline MJX plant: not run ({exc})")
        return {"error": f"not run: {exc}"}
    sc, _, xml, _ = puma_mjx("simulation", "spring")
    marm, _ = load_mjcf(xml)
    cfg, params = fj.CONTROLLERS["fcscc_ndob"], sc.params["fcscc_ndob"]

    def one(k):
        plant = sc.plant.replace(stiffness=jnp.stack([0 * k, 0 * k, k]))
        tr = mjx_rollout(marm, params, fj.exact_belief(plant), sc.reference, sc.q0, sc.qd0, config=cfg,
                         steps=steps, contact="spring", spring=plant)
        return tr.force_normal.max()

    out = {"steps": steps, "batched": []}
    with jax.numpy_rank_promotion("allow"):
        f = jax.jit(jax.vmap(one))
        for b in batches:
            ks = jnp.asarray(np.random.default_rng(0).uniform(100, 2000, b))
            try:
                t = time.perf_counter()
                jax.block_until_ready(f(ks))
                first = time.perf_counter() - t
                sec = _median_time(lambda: f(ks), 1)
            except Exception as exc:
                out["batched"].append({"batch": b, "error": type(exc).__name__})
                break
            out["batched"].append({"batch": b, "steps_per_s": b * steps / sec, "first_call_s": first})
            log(f"MJX plant batch {b:6d}: {b * steps / sec:.3g} steps/s ({steps} steps)")
    return out


def bench_fused(dtype_names, batches, steps, block, reps, log, ref_max_batch=None, backend=None):
    """The fused closed loop (:func:`fccbf_jax.jaxc.fused.monte_carlo_summary`: one generated CUDA kernel on a
    GPU with nvcc, else one Pallas kernel; generated C on a CPU) beside the same loop through ``jax.vmap``
    (the previous implementation), both reduced to the peak force and status on the fly; float32 checked
    against float64 on the same draws. The first compile of the CUDA kernel includes its nvcc build (the
    build is per dtype, not per batch, and cached)."""
    import jax.numpy as jnp
    import numpy as np

    import fccbf_jax as fj
    from fccbf_jax.jaxc.fused import C_BLOCK, monte_carlo_summary
    from fccbf_jax.sim.plant import AnalyticPlant
    from fccbf_jax.sim.rollout import loop_init, loop_step

    from fccbf_jax.jaxc import FusedOptions, default_backend
    from fccbf_jax.jaxc import cuda as fused_cuda

    cfg = fj.CONTROLLERS["fcscc_ndob"]
    backend = backend or default_backend()
    block = block or {"pallas": 128, "c": C_BLOCK, "cuda": fused_cuda.THREADS}[backend]
    out = {"steps": steps, "block": block, "backend": backend, "dtypes": {}}
    peaks = {}
    for dtype_name in dtype_names:
        dtype = getattr(jnp, dtype_name)
        sc = fj.paper_scenario("simulation", dtype=dtype)
        params = sc.params["fcscc_ndob"]

        def make_loop(k, sc=sc, params=params):
            contact = sc.plant.replace(stiffness=jnp.stack([0 * k, 0 * k, k]))
            plant = AnalyticPlant(robot=sc.robot, contact=contact, dt=jnp.asarray(sc.dt, k.dtype))
            belief = fj.exact_belief(contact)
            c0 = loop_init(plant, params, cfg, sc.reference, sc.q0, sc.qd0)
            return c0, lambda c, i: loop_step(plant, params, belief, cfg, sc.reference, c, i)

        res = {"batched": []}
        fused = jax.jit(lambda ks: monte_carlo_summary(make_loop, ks, steps, fused=True, block=block,
                                                       backend=backend))
        ref = jax.jit(lambda ks: monte_carlo_summary(make_loop, ks, steps, fused=False))
        for b in batches:
            ks = jnp.asarray(np.random.default_rng(0).uniform(100, 2000, b), dtype)
            entry = {"batch": b}
            try:
                t = time.perf_counter()
                comp = fused.lower(ks).compile()
                entry["compile_s"] = time.perf_counter() - t
                got = jax.block_until_ready(comp(ks))
                sec = _median_time(lambda: comp(ks), reps if b <= 65536 else 1)
            except Exception as exc:  # out of memory, a lowering the backend lacks: report and stop growing
                entry["error"] = type(exc).__name__ + ": " + str(exc)[:400]
                res["batched"].append(entry)
                log(f"[fused {dtype_name}] batch {b}: {entry['error']}")
                break
            peak = np.asarray(got.peak_force)
            div = (np.asarray(got.status) & fj.NONFINITE) != 0
            peaks.setdefault(b, {})[dtype_name] = (peak, div)
            entry.update(seconds=sec, steps_per_s=b * steps / sec, divergent_runs=int(div.sum()))
            opts = FusedOptions()
            if backend == "c" and opts.lanes > 1:   # the scalar C body beside the vector one
                lanes = opts.lanes
                scalar = jax.jit(lambda ks: monte_carlo_summary(make_loop, ks, steps, fused=True, block=block,
                                                                backend="c", options=opts.replace(lanes=0))
                                 ).lower(ks).compile()
                s_got = jax.block_until_ready(scalar(ks))
                s_sec = _median_time(lambda: scalar(ks), reps)
                entry.update(lanes=lanes, libmvec=opts.libmvec, scalar_c_steps_per_s=b * steps / s_sec,
                             over_scalar_c=s_sec / sec,
                             identical_to_scalar_c=all(np.array_equal(np.asarray(u), np.asarray(v))
                                                       for u, v in zip(got, s_got)))
            if ref_max_batch is None or b <= ref_max_batch:
                try:
                    want = jax.block_until_ready(ref(ks))
                    rsec = _median_time(lambda: ref(ks), 1)
                    w_peak = np.asarray(want.peak_force)
                    ok = ~div & ((np.asarray(want.status) & fj.NONFINITE) == 0)
                    entry.update(vmap_steps_per_s=b * steps / rsec, over_vmap=rsec / sec,
                                 max_peak_diff_vs_vmap_N=float(np.max(np.abs(peak - w_peak)[ok])) if ok.any() else None,
                                 status_equal_vs_vmap=bool(np.array_equal(np.asarray(got.status),
                                                                          np.asarray(want.status))))
                except Exception as exc:
                    entry["vmap_error"] = type(exc).__name__ + ": " + str(exc)[:200]
            res["batched"].append(entry)
            log(f"[fused {dtype_name}] batch {b:6d}: {entry['steps_per_s']:.3g} steps/s ({sec:.3f} s, compile "
                f"{entry['compile_s']:.1f} s)" + (f"; scalar C {entry['scalar_c_steps_per_s']:.3g} steps/s, "
                                                  f"{entry['over_scalar_c']:.2f}x, identical "
                                                  f"{entry['identical_to_scalar_c']} (libmvec {entry['libmvec']})"
                                                  if "scalar_c_steps_per_s" in entry else "")
                + (f"; vmap {entry['vmap_steps_per_s']:.3g} steps/s, "
                                                  f"{entry['over_vmap']:.1f}x; peak diff "
                                                  f"{entry['max_peak_diff_vs_vmap_N']:.2e} N"
                                                  if "vmap_steps_per_s" in entry else ""))
        if backend == "c":   # one rollout: a block of one, scalar C (the default block for a batch of 1)
            k1 = jnp.asarray([250.0], dtype)
            one = jax.jit(lambda ks: monte_carlo_summary(make_loop, ks, steps, fused=True, backend="c"))
            got, want = jax.block_until_ready(one(k1)), jax.block_until_ready(ref(k1))
            sec, rsec = _median_time(lambda: one(k1), max(reps, 3)), _median_time(lambda: ref(k1), max(reps, 3))
            res["single"] = {"steps_per_s": steps / sec, "vmap_steps_per_s": steps / rsec, "over_vmap": rsec / sec,
                             "peak_diff_vs_vmap_N": float(abs(got.peak_force[0] - want.peak_force[0]))}
            log(f"[fused {dtype_name}] single rollout: {steps / sec:.3g} steps/s (scalar C), vmap loop "
                f"{steps / rsec:.3g}; peak diff {res['single']['peak_diff_vs_vmap_N']:.2e} N")
        out["dtypes"][dtype_name] = res
    for b, d in peaks.items():  # float32 against float64 on the same draws
        if "float32" in d and "float64" in d:
            (p32, d32), (p64, d64) = d["float32"], d["float64"]
            ok = ~d32 & ~d64
            out.setdefault("f32_vs_f64", []).append({
                "batch": b, "max_peak_diff_N": float(np.max(np.abs(p32 - p64)[ok])) if ok.any() else None,
                "runs_compared": int(ok.sum()), "divergent_f32": int(d32.sum()), "divergent_f64": int(d64.sum())})
            e = out["f32_vs_f64"][-1]
            log(f"[fused] batch {b}: float32 vs float64 peak force, max |diff| {e['max_peak_diff_N']} N over "
                f"{e['runs_compared']} runs ({e['divergent_f32']} float32 / {e['divergent_f64']} float64 flagged)")
    return out


def bench_batch_grad_xla(dtype_name, batch, steps, reps, log):
    """The batched tuning loss's value_and_grad through the ``jax.vmap`` rollout (XLA), plain and with
    ``jax.checkpoint`` of each step, beside its forward: the gradient path on a GPU, where the fused
    reverse mode (generated C) does not run."""
    import jax.numpy as jnp
    import numpy as np

    import fccbf_jax as fj

    dtype = getattr(jnp, dtype_name)
    sc = fj.paper_scenario("simulation", dtype=dtype)
    cfg, params = fj.CONTROLLERS["fcscc_ndob"].replace(singular_damping=0.05), sc.params["fcscc_ndob"]
    params = params.replace(barrier=params.barrier.replace(smoothing=jnp.asarray(1e-2, dtype)))
    ks = jnp.asarray(np.random.default_rng(0).uniform(100, 2000, batch), dtype)
    contacts = fj.contact_batch(sc, ks)
    late = jnp.arange(steps) * sc.dt > 0.5
    f_d, f_max = sc.force_desired, sc.force_max   # concrete, outside the traced loss

    def loss(p, remat):
        tr = fj.batch_rollout(sc.robot, p, contacts, sc.q0, sc.qd0, config=cfg, steps=steps, dt=sc.dt,
                              remat=remat, fields=("force_normal",), engine="vmap")
        f = tr.force_normal
        return jnp.mean(jnp.maximum(f - f_max, 0.0) ** 2) + jnp.mean(jnp.where(late, (f - f_d) ** 2, 0.0))

    out = {"dtype": dtype_name, "batch": batch, "steps": steps}
    fwd = jax.jit(lambda p: loss(p, False))
    t = time.perf_counter()
    jax.block_until_ready(fwd(params))
    out["forward_first_s"] = time.perf_counter() - t
    out["forward_s"] = _median_time(lambda: fwd(params), reps)
    grads = {}
    for key, remat in (("plain", False), ("checkpoint", True)):
        vg = jax.jit(jax.value_and_grad(lambda p, remat=remat: loss(p, remat)))
        try:
            t = time.perf_counter()
            grads[key] = jax.block_until_ready(vg(params))
            first = time.perf_counter() - t
            sec = _median_time(lambda: vg(params), reps)
        except Exception as exc:  # out of memory (the plain gradient stores every step's residuals)
            out[key] = {"error": type(exc).__name__ + ": " + str(exc)[:300]}
            log(f"[grad {dtype_name}] batch {batch} {key}: {out[key]['error']}")
            continue
        out[key] = {"value_and_grad_s": sec, "first_s": first, "ratio": sec / out["forward_s"]}
        log(f"[grad {dtype_name}] batch {batch} {key}: forward {out['forward_s']:.3f} s, value_and_grad "
            f"{sec:.3f} s ({sec / out['forward_s']:.2f}x; first call {first:.1f} s)")
    if len(grads) == 2:
        out["finite"] = bool(all(np.all(np.isfinite(np.asarray(g))) for g in jax.tree_util.tree_leaves(grads)))
        out["max_abs_diff_plain_vs_checkpoint"] = float(max(
            np.max(np.abs(np.asarray(a) - np.asarray(b))) for a, b in
            zip(jax.tree_util.tree_leaves(grads["plain"]), jax.tree_util.tree_leaves(grads["checkpoint"]))))
    return out


def bench_fused_grad(dtype_name, batch, steps, block, reps, log):
    """The gradient of a tuning loss w.r.t. every gain through ``batch_rollout(fused=True)`` (generated C
    loops, CPU) beside the same through ``jax.vmap`` (the previous implementation): forward and
    value_and_grad times, their ratios, and the largest gradient difference."""
    import jax.numpy as jnp
    import numpy as np

    import fccbf_jax as fj
    from fccbf_jax.jaxc import C_BLOCK, FusedOptions

    dtype = getattr(jnp, dtype_name)
    sc = fj.paper_scenario("simulation", dtype=dtype)
    # damped J^-1 as tuning has it (fccbf-tune's default): with the paper's exact J^-1 a few runs diverge at
    # the wrist singularity, and a diverging run's gradient is NaN and its record chaotic in either path
    cfg, params = fj.CONTROLLERS["fcscc_ndob"].replace(singular_damping=0.05), sc.params["fcscc_ndob"]
    params = params.replace(barrier=params.barrier.replace(smoothing=jnp.asarray(1e-2, dtype)))
    ks = jnp.asarray(np.random.default_rng(0).uniform(100, 2000, batch), dtype)
    contacts = fj.contact_batch(sc, ks)
    f_d, f_max = sc.force_desired, sc.force_max
    late = jnp.arange(steps) * sc.dt > 0.5

    def loss(p, fused, opts=None):
        tr = fj.batch_rollout(sc.robot, p, contacts, sc.q0, sc.qd0, config=cfg, steps=steps, dt=sc.dt,
                              fused=fused, block=block, fields=("force_normal",), fused_options=opts)
        f = tr.force_normal
        return jnp.mean(jnp.maximum(f - f_max, 0.0) ** 2) + jnp.mean(jnp.where(late, (f - f_d) ** 2, 0.0))

    out = {"dtype": dtype_name, "batch": batch, "steps": steps, "block": block or C_BLOCK, "singular_damping": 0.05,
           "lanes": FusedOptions().lanes, "libmvec": FusedOptions().libmvec}
    grads = {}
    lanes = FusedOptions().lanes
    # the scalar C body (one example per call) beside the vector one, as the previous implementation
    runs = (("vmap", False, lanes), ("fused", True, lanes)) + ((("fused_scalar", True, 0),) if lanes > 1 else ())
    for name, fused, run_lanes in runs:
        opts = FusedOptions(lanes=run_lanes)
        fwd = jax.jit(lambda p, fused=fused, opts=opts: loss(p, fused, opts))
        vg = jax.jit(jax.value_and_grad(lambda p, fused=fused, opts=opts: loss(p, fused, opts)))
        t = time.perf_counter()
        jax.block_until_ready(fwd(params))
        first_fwd = time.perf_counter() - t
        t = time.perf_counter()
        grads[name] = jax.block_until_ready(vg(params))
        first_vg = time.perf_counter() - t
        t_fwd, t_vg = _median_time(lambda: fwd(params), reps), _median_time(lambda: vg(params), reps)
        out[name] = {"forward_s": t_fwd, "value_and_grad_s": t_vg, "ratio": t_vg / t_fwd,
                     "first_forward_s": first_fwd, "first_value_and_grad_s": first_vg,
                     "forward_steps_per_s": batch * steps / t_fwd}
        log(f"[fused-grad {dtype_name}] {name}: forward {t_fwd:.3f} s, value_and_grad {t_vg:.3f} s "
            f"({t_vg / t_fwd:.2f}x; first calls {first_fwd:.1f} s and {first_vg:.1f} s with compiling)")
    diff = [float(np.max(np.abs(np.asarray(a) - np.asarray(b)) / (np.abs(np.asarray(b)) + 1e-30)))
            for a, b in zip(jax.tree_util.tree_leaves(grads["fused"][1]), jax.tree_util.tree_leaves(grads["vmap"][1]))
            if np.any(np.asarray(b) != 0)]
    out["max_rel_grad_diff"] = max(diff) if diff else None
    out["fused_vg_over_vmap_forward"] = out["fused"]["value_and_grad_s"] / out["vmap"]["forward_s"]
    out["fused_vg_speedup_over_vmap_vg"] = out["vmap"]["value_and_grad_s"] / out["fused"]["value_and_grad_s"]
    log(f"[fused-grad {dtype_name}] fused value_and_grad = {out['fused_vg_over_vmap_forward']:.2f}x the vmap "
        f"forward, {out['fused_vg_speedup_over_vmap_vg']:.1f}x faster than vmap value_and_grad; largest relative "
        f"gradient difference {out['max_rel_grad_diff']:.2e}")
    if "fused_scalar" in out:
        out["fused_over_scalar_vg"] = out["fused_scalar"]["value_and_grad_s"] / out["fused"]["value_and_grad_s"]
        out["identical_to_scalar_c"] = all(np.array_equal(np.asarray(a), np.asarray(b)) for a, b in zip(
            jax.tree_util.tree_leaves(grads["fused"]), jax.tree_util.tree_leaves(grads["fused_scalar"])))
        log(f"[fused-grad {dtype_name}] vector C body: value_and_grad {out['fused_over_scalar_vg']:.2f}x faster than "
            f"the scalar C body; value and gradient identical: {out['identical_to_scalar_c']}")
    return out


def bench_arms(robots, steps, mjx_steps, log):
    """Single-rollout speed of the analytic closed loop (NDOB-FCSCC, sec. V-like task, float64) on each arm,
    and of MJX compiled from the same URDF (spring contact) beside it: steps/s and the ratio."""
    import fccbf_jax as fj
    from fccbf_jax.apps.reproduce import _run

    out = {}
    for name in robots:
        try:
            sc = fj.paper_scenario("simulation", robot=name)
        except fj.ValidationError as exc:  # the optional example-robot-data is absent
            log(f"arm {name}: not run ({exc})")
            out[name] = {"error": f"not run: {exc}"}
            continue
        cfg, params = fj.CONTROLLERS["fcscc_ndob"], sc.params["fcscc_ndob"]
        f = lambda: _run(sc.robot, params, sc.belief, sc.plant, sc.reference, sc.q0, sc.qd0,  # noqa: E731
                         config=cfg, steps=steps, dt=sc.dt).force_normal
        t = time.perf_counter()
        jax.block_until_ready(f())
        first = time.perf_counter() - t
        sec = _median_time(f, 3)
        row = {"n_joints": sc.robot.n_joints, "steps_per_s": steps / sec, "first_call_s": first}
        log(f"arm {name:8s} ({sc.robot.n_joints} joints) analytic: {steps / sec:.3g} steps/s "
            f"(compile + first run {first:.1f} s)")
        if name != "puma560":
            try:
                from fccbf_jax.robots.registry import urdf_path
                from fccbf_jax.robots.urdf import mujoco_model
                from fccbf_jax.sim.mjx_plant import mjx_arm, mjx_rollout

                with open(urdf_path(name)) as fh:
                    marm, _ = mjx_arm(mujoco_model(fh.read(), sc.robot, timestep=sc.dt))
                g = jax.jit(lambda p: mjx_rollout(marm, p, sc.belief, sc.reference, sc.q0, sc.qd0, config=cfg,
                                                  steps=mjx_steps, contact="spring", spring=sc.plant).force_normal)
                jax.block_until_ready(g(params))
                msec = _median_time(lambda: g(params), 1)
                row.update(mjx_steps_per_s=mjx_steps / msec, analytic_over_mjx=(steps / sec) / (mjx_steps / msec))
                log(f"arm {name:8s} MJX from the same URDF: {mjx_steps / msec:.3g} steps/s "
                    f"(analytic / MJX = {row['analytic_over_mjx']:.1f})")
            except ImportError as exc:
                row["mjx_error"] = f"not run: {exc}"
        out[name] = row
    return out


def bench_sharding(total_batch, per_device, steps, dtype_name, tune_batch, log):
    """Steps/s of the sharded batch (``fccbf_jax.sim.sharding``) on 1, 2, 4, ... of the devices JAX sees:
    a fixed total batch (strong scaling) and a fixed batch per device (weak scaling); and the time of one
    sharded tuning step (value_and_grad, ``tune_batch`` stiffnesses; 0 skips it)."""
    import jax.numpy as jnp
    import numpy as np

    import fccbf_jax as fj
    from fccbf_jax.sim.sharding import batch_mesh, shard_batch

    dtype = getattr(jnp, dtype_name)
    sc = fj.paper_scenario("simulation", dtype=dtype)
    cfg, params = fj.CONTROLLERS["fcscc_ndob"], sc.params["fcscc_ndob"]

    def summary(k):
        plant = sc.plant.replace(stiffness=jnp.stack([0 * k, 0 * k, k]))
        tr = fj.rollout(sc.robot, params, fj.exact_belief(plant), plant, sc.reference, sc.q0, sc.qd0,
                        config=cfg, steps=steps, engine="vmap")
        return tr.force_normal.max(), tr.status[-1]

    run = jax.jit(jax.vmap(summary))
    n_dev = len(jax.devices())
    counts = [d for d in (1, 2, 4, 8, 16) if d <= n_dev]
    res = {"devices_seen": n_dev, "device": str(jax.devices()[0].device_kind), "dtype": dtype_name, "steps": steps,
           "strong": [], "weak": [], "tune_step": []}
    rng = np.random.default_rng(0)
    for kind, sizes in (("strong", [(d, total_batch) for d in counts]), ("weak", [(d, per_device * d) for d in counts])):
        for d, b in sizes:
            mesh = batch_mesh(d)
            ks = shard_batch(jnp.asarray(rng.uniform(100, 2000, b), dtype), mesh)
            t = time.perf_counter()
            jax.block_until_ready(run(ks))
            first = time.perf_counter() - t
            sec = _median_time(lambda ks=ks: run(ks), 3)
            entry = {"devices": d, "batch": b, "seconds": sec, "first_call_s": first,
                     "steps_per_s": b * steps / sec}
            res[kind].append(entry)
            # per-device efficiency against the one-device run of the same kind
            entry["efficiency_per_device"] = entry["steps_per_s"] / (res[kind][0]["steps_per_s"] * d)
            log(f"[sharding {kind}] {d} devices, batch {b}: {entry['steps_per_s']:.3g} steps/s "
                f"(efficiency per device {entry['efficiency_per_device']:.2f})")
    if tune_batch:
        from fccbf_tuning import TuningProblem

        for d in counts:
            if tune_batch % d:
                continue
            pb = TuningProblem(scenario="experiment", batch_size=tune_batch, horizon=steps, devices=d)
            theta, batch = pb.initial_theta(), pb.training_batch()
            t = time.perf_counter()
            jax.block_until_ready(pb.value_and_grad(theta, batch))
            first = time.perf_counter() - t
            sec = _median_time(lambda pb=pb, theta=theta, batch=batch: pb.value_and_grad(theta, batch), 2)
            res["tune_step"].append({"devices": d, "batch": tune_batch, "seconds": sec, "first_call_s": first})
            log(f"[sharding tune] {d} devices, batch {tune_batch}: {sec:.3f} s per value_and_grad")
    return res


def _math_note(libmvec) -> str:
    return " (glibc's vector math, libmvec, within a few ulp of libm)." if libmvec else " (libm lane by lane)."


def to_markdown(r):
    m = r["machine"]
    gpu = m["backend"] == "gpu"
    lines = [f"Machine: {m['device']} ({m['backend']}), CPU {m['cpu']} x {m['cores']}, jax {m['jax']}, "
             f"Python {m['python']}. NDOB-FCSCC, Puma 560, {r['steps']} steps at 1 kHz.", "",
             "| quantity | float64 | float32 | target |", "|---|---|---|---|"]
    d64, d32 = r["dtypes"].get("float64", {}), r["dtypes"].get("float32", {})

    def row(name, f, target=""):
        v = [f(d) if d else "-" for d in (d64, d32)]
        lines.append(f"| {name} | {v[0]} | {v[1]} | {target} |")

    row("compile (s)", lambda d: f"{d['compile_s']:.2f}", "<= 10")
    row("single rollout (steps/s)", lambda d: f"{d['single_steps_per_s']:.3g}", "" if gpu else ">= 1e5")
    bs = sorted({e["batch"] for d in (d64, d32) if d for e in d["batched"]})
    for b in bs:
        def cell(d, b=b):
            e = next((e for e in d["batched"] if e["batch"] == b), None)
            if e is None:
                return "-"
            return e.get("error", "failed")[:40] if "steps_per_s" not in e else f"{e['steps_per_s']:.3g}"
        tgt = (">= 1e9 (f32, large batch)" if gpu else ">= 2e6") if b == bs[-1] else ""
        row(f"batch {b} (steps/s)", cell, tgt)
    row("value_and_grad / forward", lambda d: f"{d['grad_plain']['ratio']:.2f}", "<= 4")
    row("value_and_grad / forward, jax.checkpoint", lambda d: f"{d['grad_checkpoint']['ratio']:.2f}", "")
    row("grad temp memory (MB)", lambda d: f"{(d['grad_plain']['temp_bytes'] or 0) / 1e6:.1f}", "")
    row("grad temp memory, jax.checkpoint (MB)", lambda d: f"{(d['grad_checkpoint']['temp_bytes'] or 0) / 1e6:.1f}", "")
    lines.append("")
    p = r.get("projection", {})
    if p:
        lines.append(f"Projection (float64, {p['instances']} random 6-D instances): closed form "
                     f"{p['closed_form_us_per_instance']:.3g} us, jaxopt OSQP {p.get('osqp_us_per_instance', float('nan')):.3g} us "
                     f"per instance ({p.get('speedup', float('nan')):.3g}x); largest difference {p.get('max_abs_difference')}.")
    setup = r.get("setup", {})
    if r.get("latency") or r.get("paced") or r.get("latency_limits"):
        lines += ["", f"Call setup: {'pinned to CPU ' + str(setup['pin_cpu']) if setup.get('pin_cpu') is not None else 'not pinned'}, "
                  f"async dispatch {'on' if setup.get('async_dispatch', True) else 'off'}."]
    lines += latency_markdown(r.get("latency", {}), r.get("paced", {}), r.get("latency_limits"))
    bl = r.get("baseline_mujoco_numpy", {})
    if "steps_per_s" in bl:
        ours = d64.get("single_steps_per_s")
        lines.append(f"Baseline, MuJoCo C + NumPy controller/observer + quadprog QP: {bl['steps_per_s']:.3g} steps/s; "
                     + (f"fccbf-jax single rollout (float64) is {ours / bl['steps_per_s']:.2f}x that; " if ours else "")
                     + f"peak force "
                     f"{bl['peak_force_N']:.3f} N there.")
    elif bl:
        lines.append(f"Baseline MuJoCo C + NumPy: {bl.get('error')}.")
    mj = r.get("baseline_mjx", {})
    if mj.get("batched"):
        ours = {e["batch"]: e.get("steps_per_s") for e in d64.get("batched", [])}
        cells = []
        for e in mj["batched"]:
            if "steps_per_s" in e:
                ratio = ours.get(e["batch"])
                cells.append(f"batch {e['batch']}: {e['steps_per_s']:.3g} steps/s"
                             + (f" (fccbf-jax float64 plant {ratio / e['steps_per_s']:.3g}x)" if ratio else ""))
        lines.append(f"Baseline, MJX plant + the same JAX controller (float64, {mj['steps']} steps): " + "; ".join(cells) + ".")
    elif mj:
        lines.append(f"Baseline MJX plant: {mj.get('error')}.")
    fu = r.get("fused", {})
    if fu.get("dtypes"):
        mjx = {e["batch"]: e["steps_per_s"] for e in r.get("baseline_mjx", {}).get("batched", []) if "steps_per_s" in e}
        how = {"pallas": "one Pallas kernel", "cuda": "one generated CUDA kernel, a thread per example",
               "c": "generated C, OpenMP over blocks"}[fu.get("backend", "pallas")]
        lines += ["", f"Fused batched rollout (fccbf_jax.jaxc.fused: {how}; block {fu['block']}, {fu['steps']} "
                  "steps, peak force and status reduced on the fly) beside the same loop through jax.vmap, and "
                  "the MJX plant of this run (float64):", "",
                  "| dtype | batch | kernel (steps/s) | vmap loop (steps/s) | kernel / vmap | kernel / MJX | "
                  "max peak diff vs vmap (N) | compile (s) |", "|---|---|---|---|---|---|---|---|"]
        for dn, d in fu["dtypes"].items():
            for e in d["batched"]:
                if "steps_per_s" not in e:
                    lines.append(f"| {dn} | {e['batch']} | {e.get('error', '-')[:120]} | - | - | - | - | - |")
                    continue
                vm = f"{e['vmap_steps_per_s']:.3g}" if "vmap_steps_per_s" in e else "-"
                ov = f"{e['over_vmap']:.1f}" if "over_vmap" in e else "-"
                om = f"{e['steps_per_s'] / mjx[e['batch']]:.1f}" if e["batch"] in mjx else "-"
                dd = e.get("max_peak_diff_vs_vmap_N")
                lines.append(f"| {dn} | {e['batch']} | {e['steps_per_s']:.3g} | {vm} | {ov} | {om} | "
                             f"{'-' if dd is None else f'{dd:.2e}'} | {e['compile_s']:.1f} |")
        for dn, d in fu["dtypes"].items():
            for e in d["batched"]:
                if "scalar_c_steps_per_s" in e:
                    lines.append(f"\nC body in vectors of {e['lanes']} examples ({dn}, batch {e['batch']}): "
                                 f"{e['steps_per_s']:.3g} steps/s against {e['scalar_c_steps_per_s']:.3g} for the "
                                 f"scalar C body, one example per call, in this run ({e['over_scalar_c']:.2f}x); "
                                 f"results identical: {e['identical_to_scalar_c']}{_math_note(e.get('libmvec'))}")
        for dn, d in fu["dtypes"].items():
            if "single" in d:
                e = d["single"]
                lines.append(f"\nSingle rollout ({dn}), generated C with a block of one: {e['steps_per_s']:.3g} steps/s "
                             f"against {e['vmap_steps_per_s']:.3g} for the same loop through XLA ({e['over_vmap']:.1f}x); "
                             f"peak force difference {e['peak_diff_vs_vmap_N']:.2e} N.")
        for e in fu.get("f32_vs_f64", []):
            lines.append(f"\nfloat32 vs float64 (kernel, batch {e['batch']}): peak force max |diff| "
                         f"{e['max_peak_diff_N']} N over {e['runs_compared']} runs ({e['divergent_f32']} float32 and "
                         f"{e['divergent_f64']} float64 runs flagged NONFINITE, not compared).")
    fg = r.get("fused_grad")
    if fg:
        lines += ["", f"Gradient of a tuning loss w.r.t. every gain ({fg['dtype']}, batch {fg['batch']}, {fg['steps']} "
                  "steps, damped J^-1 as in tuning): batch_rollout(fused=True) (generated C forward and reverse loops, block "
                  f"{fg['block']}) beside jax.vmap:", "",
                  "| path | forward (s) | value_and_grad (s) | value_and_grad / forward | first calls, compiling (s) |",
                  "|---|---|---|---|---|"]
        for name in ("vmap", "fused", "fused_scalar"):
            if name not in fg:
                continue
            e = fg[name]
            lines.append(f"| {name} | {e['forward_s']:.3f} | {e['value_and_grad_s']:.3f} | {e['ratio']:.2f} | "
                         f"{e['first_forward_s']:.1f} + {e['first_value_and_grad_s']:.1f} |")
        lines.append(f"\nFused value_and_grad / vmap forward: {fg['fused_vg_over_vmap_forward']:.2f}; "
                     f"{fg['fused_vg_speedup_over_vmap_vg']:.1f}x faster than vmap's value_and_grad; largest "
                     f"relative gradient difference {fg['max_rel_grad_diff']:.2e}.")
        if "fused_over_scalar_vg" in fg:
            lines.append(f"\nfused: the C body in vectors of {fg['lanes']} examples; fused_scalar: the scalar C body, "
                         f"one example per call (the previous implementation), in this run: value_and_grad "
                         f"{fg['fused_over_scalar_vg']:.2f}x faster, value and gradient identical: "
                         f"{fg['identical_to_scalar_c']}{_math_note(fg.get('libmvec'))}")
    arms = r.get("arms", {})
    if arms:
        lines += ["", "Arms, single NDOB-FCSCC rollout (float64, sec. V-like task), analytic plant beside MJX compiled "
                  "from the same URDF:", "", "| arm | joints | analytic (steps/s) | MJX (steps/s) | analytic / MJX |",
                  "|---|---|---|---|---|"]
        for name, a in arms.items():
            if "steps_per_s" not in a:
                lines.append(f"| {name} | - | {a.get('error', '-')} | - | - |")
                continue
            mjx_cell = f"{a['mjx_steps_per_s']:.3g}" if "mjx_steps_per_s" in a else a.get("mjx_error", "-")
            ratio = f"{a['analytic_over_mjx']:.1f}" if "analytic_over_mjx" in a else "-"
            lines.append(f"| {name} | {a['n_joints']} | {a['steps_per_s']:.3g} | {mjx_cell} | {ratio} |")
    sh = r.get("sharding", {})
    if sh:
        lines += ["", f"Sharded batch (NDOB-FCSCC, {sh['dtype']}, {sh['steps']} steps; {sh['devices_seen']} x "
                  f"{sh['device']}):", "", "| scaling | devices | batch | steps/s | efficiency per device |",
                  "|---|---|---|---|---|"]
        for kind in ("strong", "weak"):
            for e in sh[kind]:
                lines.append(f"| {kind} | {e['devices']} | {e['batch']} | {e['steps_per_s']:.3g} | "
                             f"{e['efficiency_per_device']:.2f} |")
        for e in sh.get("tune_step", []):
            lines.append(f"| tuning step (value_and_grad) | {e['devices']} | {e['batch']} | {e['seconds']:.3f} s | - |")
    return "\n".join(lines) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__)
    ap.add_argument("--out", default="bench-out", help="output folder (refused if non-empty unless --force)")
    ap.add_argument("--force", action="store_true")
    ap.add_argument("--batches", default=None, help="comma-separated batch sizes (default: CPU 1..4096, GPU 1..65536)")
    ap.add_argument("--dtypes", default="float64,float32")
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--latency-calls", type=int, default=100_000, help="calls per latency variant (default: %(default)s)")
    ap.add_argument("--paced-seconds", type=float, default=60.0, help="seconds of each paced 1 kHz loop (default: %(default)s)")
    ap.add_argument("--paced-spin", type=float, default=3e-4,
                    help="seconds the paced loop busy-waits before each tick after sleeping (default: %(default)s; "
                         "0.001 or more: it never sleeps, as a real-time thread on an isolated core)")
    ap.add_argument("--mjx-steps", type=int, default=300, help="horizon of the MJX baseline (it is slow on a CPU)")
    ap.add_argument("--mjx-batches", default=None, help="batch sizes of the MJX baseline (default: those of --batches, "
                    "up to 65536 on a GPU and 16 on a CPU)")
    ap.add_argument("--pin-cpu", type=int, default=None,
                    help="run on this one CPU core (all of JAX's threads too): the real-time setup of docs/realtime.md")
    ap.add_argument("--no-async-dispatch", action="store_true",
                    help="jax_cpu_enable_async_dispatch=False: a call runs on the calling thread (lower latency)")
    ap.add_argument("--arms", default="puma560,panda,ur5", help="arms of the single-rollout comparison (default: "
                    "%(default)s; the URDF arms need the optional example-robot-data)")
    ap.add_argument("--shard-batch", type=int, default=None,
                    help="total batch of the strong-scaling run (default: CPU 256, GPU 65536)")
    ap.add_argument("--shard-per-device", type=int, default=None,
                    help="batch per device of the weak-scaling run (default: CPU 128, GPU 32768)")
    ap.add_argument("--shard-tune-batch", type=int, default=None,
                    help="stiffnesses of the sharded tuning step (default: CPU 0 = skipped, GPU 4096)")
    ap.add_argument("--fused-batches", default=None,
                    help="batch sizes of the fused rollout (default: GPU 4096,65536,262144; CPU 1024,4096)")
    ap.add_argument("--fused-block", type=int, default=None,
                    help="examples per program (GPU, default 128) or per C block (CPU, default 8) of the fused rollouts")
    ap.add_argument("--fused-backend", choices=("cuda", "pallas", "c"), default=None,
                    help="backend of part fused (default: cuda on a GPU where nvcc is found, else pallas; c on a CPU)")
    ap.add_argument("--fused-ref-max-batch", type=int, default=None,
                    help="largest batch at which the vmap loop runs beside the kernel (default: every batch)")
    ap.add_argument("--fused-grad-batch", type=int, default=128,
                    help="batch of the fused gradient's run (part fused-grad, CPU; default: %(default)s)")
    ap.add_argument("--skip", default="", help="comma list of: rollout,projection,latency,latency-limits,paced,"
                                               "baseline,mjx,arms,sharding,fused,fused-grad")
    ap.add_argument("--only", default="", help="comma list of the parts to run (default: all but those in --skip)")
    args = ap.parse_args(argv)
    try:
        batch_lists = {name: _int_list(name, getattr(args, name.lstrip("-").replace("-", "_")))
                       for name in ("--batches", "--mjx-batches", "--fused-batches")}
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    parts = {"rollout", "projection", "latency", "latency-limits", "paced", "baseline", "mjx", "arms", "sharding",
             "fused", "fused-grad"}
    only = set(filter(None, args.only.split(",")))
    skip = set(filter(None, args.skip.split(","))) | ((parts - only) if only else set())
    if (only | skip) - parts:
        print(f"error: --only/--skip: unknown parts {sorted((only | skip) - parts)}; accepted: {sorted(parts)}",
              file=sys.stderr)
        return 2

    if args.pin_cpu is not None:
        try:  # before the CPU backend starts its threads, so they inherit it
            os.sched_setaffinity(0, {args.pin_cpu})
        except (OSError, ValueError) as exc:
            print(f"error: --pin-cpu {args.pin_cpu}: {exc}", file=sys.stderr)
            return 2
    if args.no_async_dispatch:
        jax.config.update("jax_cpu_enable_async_dispatch", False)
    jax.config.update("jax_enable_x64", True)
    from fccbf_jax.files import OutputFolder

    try:
        claim = OutputFolder(args.out, args.force)
    except OSError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    with claim as out:
        return _run(args, out, skip, batch_lists)


def _int_list(flag, text):
    """``"1,16,256"`` as a list of positive integers (None where the option was not given)."""
    if text is None:
        return None
    try:
        vals = [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise ValueError(f"{flag}: expected a comma-separated list of integers >= 1, got {text!r}") from None
    if not vals or min(vals) < 1:
        raise ValueError(f"{flag}: expected a comma-separated list of integers >= 1, got {text!r}")
    return vals


def _run(args, out, skip, batch_lists) -> int:
    from fccbf_jax.files import write_text_atomic

    gpu = jax.default_backend() == "gpu"
    batches = batch_lists["--batches"] or ([1, 16, 256, 4096, 16384, 65536] if gpu else [1, 16, 256, 1024, 4096])
    log = lambda s: print(s, flush=True)  # noqa: E731
    import datetime

    r = {"machine": machine_info(), "commit": commit_id(), "date": datetime.date.today().isoformat(),
         "steps": args.steps, "targets": TARGETS, "dtypes": {},
         "setup": {"pin_cpu": args.pin_cpu, "async_dispatch": not args.no_async_dispatch}}
    log(f"machine: {r['machine']}")
    for dt in ([] if "rollout" in skip else args.dtypes.split(",")):
        r["dtypes"][dt] = bench_dtype(dt, batches, args.steps, args.reps, log)
        write_text_atomic(out / "results.json", json.dumps(r, indent=2))
    save = lambda: write_text_atomic(out / "results.json", json.dumps(r, indent=2))  # noqa: E731
    if "projection" not in skip:
        r["projection"] = bench_projection(4096, log)
        save()
    if "latency" not in skip:
        r["latency"] = bench_latency(args.latency_calls, log)
        save()
    if "latency-limits" not in skip:
        r["latency_limits"] = bench_latency_limits(args.latency_calls, log)
        save()
    if "paced" not in skip:
        r["paced"] = bench_paced(args.paced_seconds, log, spin=args.paced_spin)
        save()
    if "baseline" not in skip:
        r["baseline_mujoco_numpy"] = bench_baseline(args.steps, log)
        save()
    if "mjx" not in skip:
        # vmapped MJX on a CPU is slower than unbatched (126 vs 512 steps/s at batch 16): keep it small there
        mjx_batches = batch_lists["--mjx-batches"] or [b for b in batches if b <= (65536 if gpu else 16)]
        r["baseline_mjx"] = bench_mjx(mjx_batches, args.mjx_steps, log)
    if "fused" not in skip:
        f_batches = batch_lists["--fused-batches"] or ([4096, 65536, 262144] if gpu else [1024, 4096])
        r["fused"] = bench_fused(args.dtypes.split(","), f_batches, args.steps, args.fused_block, args.reps, log,
                                 ref_max_batch=args.fused_ref_max_batch, backend=args.fused_backend)
        save()
    if "fused-grad" not in skip:
        if gpu:   # the fused reverse mode is generated C (a CPU path): the XLA vmap gradient, plain and remat
            r["grad_gpu"] = {dt: bench_batch_grad_xla(dt, args.fused_grad_batch, args.steps, args.reps, log)
                             for dt in args.dtypes.split(",")}
        else:
            r["fused_grad"] = bench_fused_grad("float64", args.fused_grad_batch, args.steps, args.fused_block,
                                               args.reps, log)
        save()
    if "arms" not in skip:
        r["arms"] = bench_arms([a for a in args.arms.split(",") if a], args.steps, args.mjx_steps, log)
        save()
    if "sharding" not in skip:
        r["sharding"] = bench_sharding(args.shard_batch or (65536 if gpu else 256),
                                       args.shard_per_device or (32768 if gpu else 128), args.steps,
                                       "float32" if gpu else "float64",
                                       args.shard_tune_batch if args.shard_tune_batch is not None else
                                       (4096 if gpu else 0), log)
    save()
    md = to_markdown(r)
    write_text_atomic(out / "results.md", md)
    print(md)
    return 0
