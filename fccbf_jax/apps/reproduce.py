"""Reproduce the paper's sec. V simulation and sec. VI experiment (in simulation).

Runs impedance control, FCSCC and NDOB-FCSCC, writes figures corresponding to
Fig. 4(a), 4(b) and 5 (simulation) or Fig. 8(a), 8(b) and 9 (experiment),
``summary.json`` and ``metrics.json`` (the two projection metrics side by side).
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import jax
import numpy as np

from ..files import prepare_output_dir, write_text_atomic
from ..sim.metrics import summarize
from ..sim.rollout import rollout_configs, rollout_jit
from .loop_options import loop_record, told_config
from ..scenarios import CONTROLLERS, paper_scenario

__all__ = ["run_scenario", "reproduce", "format_table", "prepare_output_dir", "write_text_atomic"]

FIGURES = {
    "simulation": ("fig4a_force.png", "fig4b_position.png", "fig5_control.png"),
    "experiment": ("fig8a_force.png", "fig8b_position.png", "fig9_control.png"),
}

_run = rollout_jit   # shared with fccbf_jax.simulate: one compiled program per configuration


def _program(sc, configs, loop):
    """The scenario's controllers as one jitted program (:func:`~fccbf_jax.sim.rollout.rollout_configs`):
    the arm, its start and ``dt`` closed over (constants XLA folds), the gains, belief, surface and
    reference its arguments."""
    key = (id(sc.robot), configs, sc.steps, float(sc.dt), loop)
    hit = _PROGRAMS.get(key)
    if hit is None or hit[0] is not sc.robot:
        fn = jax.jit(lambda params, belief, plant, reference: rollout_configs(
            sc.robot, params, belief, plant, reference, sc.q0, sc.qd0, configs=configs, steps=sc.steps, dt=sc.dt,
            loop=loop))
        hit = _PROGRAMS[key] = (sc.robot, fn)
    return hit[1]


_PROGRAMS: dict = {}


def _load_plotting() -> None:
    """Matplotlib and the figures' module loaded (run beside the compile: its second or so costs nothing
    there). A failure here is left to the plotting itself to report."""
    try:
        from .plotting import _plt

        plt = _plt()                          # the Agg backend: no display, no GUI thread
        fig = plt.figure()
        fig.text(0.5, 0.5, "fccbf-jax")       # the fonts loaded too
        fig.canvas.draw()
        plt.close(fig)
    except Exception:  # noqa: BLE001
        pass


def _constants_digest(sc) -> str:
    """The SHA-256 of what :func:`_program` closes over: the arm (its tree and arrays), its start, ``dt``."""
    import hashlib

    leaves, tree = jax.tree_util.tree_flatten((sc.robot, sc.q0, sc.qd0, sc.dt))
    h = hashlib.sha256(str(tree).encode())
    for x in leaves:
        x = np.asarray(x)
        h.update(f"{x.dtype}{x.shape}".encode() + x.tobytes())
    return h.hexdigest()


def run_scenario(name: str, metric: str = "task", dtype=None, progress=print, barrier: str = "paper",
                 interval=None, robot="puma560", loop=None, untold=False, store: bool = False, built=None):
    """Roll out the three controllers (and the other metric) of one scenario.

    ``barrier``: the FCSCC runs' barrier (``"paper"``: the reproduction);
    ``interval``: ``(K_lo, K_hi)`` told to the robust barrier (default: the
    true stiffness at both ends). The plant is always the paper's.
    ``robot``: the arm (:func:`~fccbf_jax.apps.scenarios.paper_scenario`). ``loop``: the robot's loop
    (:class:`~fccbf_jax.sim.loop.LoopSpec`, default the ideal one), told to every controller unless
    ``untold`` (:func:`~fccbf_jax.apps.loop_options.told_config`). Every run is one lane of one
    compiled program (:func:`_program`); ``store``: that program is kept in the user's cache and loaded from
    it by the next process (:func:`fccbf_jax.jaxc.cached_executable`; the command does this). ``built``:
    the scenario already built from these arguments (the command's checks build it), else it is built here.
    """
    sc = built if built is not None else paper_scenario(name, dtype=dtype, robot=robot)
    belief = sc.belief if interval is None else sc.interval_belief(*interval)
    other = "torque" if metric == "task" else "task"
    runs = {key: (cfg if not cfg.safety_filter else cfg.replace(metric=metric, barrier=barrier))
            for key, cfg in CONTROLLERS.items()}
    for key in ("fcscc", "fcscc_ndob"):
        runs[f"{key}_{other}_metric"] = CONTROLLERS[key].replace(metric=other, barrier=barrier)
    keys = list(runs)
    configs = tuple(told_config(runs[k], loop, untold, robot=sc.robot) for k in keys)
    params = tuple(sc.params[k.replace(f"_{other}_metric", "")] for k in keys)
    t0 = time.perf_counter()
    program = _program(sc, configs, loop)
    args = (params, belief, sc.plant, sc.reference)
    side = None
    if store:
        import threading

        from ..jaxc import cached_executable, source_digest

        # the figures' imports beside the program's compile or load and its run (neither holds Python's lock)
        side = threading.Thread(target=_load_plotting, name="reproduce-plotting", daemon=True)
        side.start()
        program = cached_executable(program, args, name=f"reproduce_{name}", key_parts=[
            source_digest(Path(__file__).parents[1]), name, _constants_digest(sc), repr(configs), sc.steps,
            repr(loop)])
    tr = jax.tree_util.tree_map(np.asarray, jax.block_until_ready(program(*args)))
    if side is not None:
        side.join()
    timing = {"program_s": time.perf_counter() - t0, "runs": len(keys), "steps": sc.steps}
    trajs = {k: jax.tree_util.tree_map(lambda x, i=i: x[i], tr) for i, k in enumerate(keys)}
    progress(f"  {name}: {len(keys)} runs ({', '.join(keys)}) as one program: {timing['program_s']:.2f} s "
             f"(compile + {sc.steps} steps)")
    summ = {
        key: summarize(tr, sc.force_desired, sc.force_max, np.asarray(sc.reference.pose[:3]), np.asarray(sc.plant.normal))
        for key, tr in trajs.items()
    }
    return sc, trajs, summ, timing


def format_table(summ: dict, keys=None) -> str:
    cols = ("peak_force_N", "final_force_N", "max_violation_N", "settling_time_s", "max_tangential_drift_m")
    keys = keys or list(summ)
    head = "| controller | peak F (N) | final F (N) | max F - F_max (N) | settling 2 % (s) | tangential drift (m) | diverged |"
    lines = [head, "|" + "---|" * 7]
    for k in keys:
        s = summ[k]
        vals = []
        for c in cols:
            v = s[c]
            vals.append("never" if v is None else (f"{v:.4f}" if c != "settling_time_s" else f"{v:.3f}"))
        lines.append(f"| {k} | " + " | ".join(vals) + f" | {'yes' if s['diverged'] else 'no'} |")
    return "\n".join(lines)


def reproduce(scenario: str, out, force: bool = False, metric: str = "task", dtype=None, progress=print,
              barrier: str = "paper", interval=None, robot="puma560", loop=None, untold=False,
              store: bool = False, built=None) -> dict:
    from .plotting import (
        plot_control,
        plot_forces,
        plot_metric_comparison,
        plot_positions,
    )

    out = prepare_output_dir(out, force)
    sc, trajs, summ, timing = run_scenario(scenario, metric, dtype, progress, barrier, interval, robot, loop, untold,
                                           store, built)
    main = {k: trajs[k] for k in CONTROLLERS}
    f_force, f_pos, f_ctrl = FIGURES[scenario]
    tag = "sec. V simulation" if scenario == "simulation" else "sec. VI experiment (simulated)"
    if sc.robot.name != "puma560":
        tag = f"{sc.robot.name}, {tag}-like"
    if barrier != "paper":
        told = "true K" if interval is None else f"K in [{interval[0]:g}, {interval[1]:g}] N/m"
        tag += f", {barrier} barrier told {told}"
    if loop is not None:
        tag += f", {loop.name} loop"
    k_env = float(sc.plant.normal_stiffness)
    plot_forces(main, sc.force_max, out / f_force, f"Contact force, {tag}, K_env = {k_env:g} N/m")
    surface_z = float(sc.plant.origin[2])
    plot_positions(main, surface_z, float(sc.reference.pose[2]), out / f_pos, f"Compliance position, {tag}")
    plot_control(main, out / f_ctrl, f"gamma and gamma_d in Cartesian space (z), {tag}")
    other = "torque" if metric == "task" else "task"
    cmp = {f"fcscc ({metric})": trajs["fcscc"], f"fcscc ({other})": trajs[f"fcscc_{other}_metric"],
           f"fcscc_ndob ({metric})": trajs["fcscc_ndob"], f"fcscc_ndob ({other})": trajs[f"fcscc_ndob_{other}_metric"]}
    plot_metric_comparison(cmp, sc.force_max, out / "metric_comparison.png", f"QP metric: {metric} vs {other}, {tag}")

    summary = {k: summ[k] for k in CONTROLLERS}
    write_text_atomic(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    metrics = {
        "default_metric": metric,
        "scenario": scenario,
        "robot": sc.robot.name,
        "barrier": barrier,
        "belief_interval_N_per_m": None if interval is None else list(interval),
        "loop": loop_record(loop, untold),
        "machine": _machine(),
        "dtype": str(np.asarray(sc.q0).dtype),
        "engine": "vmap: XLA's lax.scan loop, every run of the table one lane of one compiled program "
                  "(fccbf_jax.sim.rollout.rollout_configs)",
        "timing": {**timing, "note": "the program's first call here: built or loaded, then run"},
        "runs": summ,
    }
    write_text_atomic(out / "metrics.json", json.dumps(metrics, indent=2) + "\n")
    return {"summary": summary, "all": summ, "out": str(out)}


def _machine() -> dict:
    import platform

    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "jax": jax.__version__, "backend": jax.default_backend()}
