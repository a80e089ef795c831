"""Latency of one controller step called from a user's loop, and a paced 1 kHz loop.

Variants (each fed the same recorded states of the paper's simulation run):

* ``pytree``: ``jax.jit(controller_step)`` on pytrees (TaskState, state, ...),
  torques converted to NumPy;
* ``flat_task``: :class:`fccbf_jax.RealtimeController` in task mode, AOT
  compiled, one flat measurement (the robot's dynamic quantities);
* ``flat_joint``: the same in joint mode (``[q, qd, force]`` in; the step
  computes the Puma 560's dynamics itself);
* ``exported``: the joint-mode step exported with ``jax.export`` and called
  through ``fccbf_exported.py`` (jax only);
* ``c_task``, ``c_joint``: the same steps generated as C from their jaxprs
  (:meth:`fccbf_jax.RealtimeController.compile_c`), compiled with the system's
  ``cc -O3`` (``realtime.C_FLAGS``) and called through ``ctypes`` (no XLA runtime);
* ``numpy``: :func:`fccbf_jax.deploy.numpy_step.numpy_controller_step` (task state in);
* ``empty``: an AOT-compiled identity of the flat measurement, the floor of a
  compiled call from NumPy on this machine; ``c_empty``: that identity
  generated as C and called the same way as ``c_*`` (the floor of a ``ctypes``
  call: the input copied into a buffer of known address, the output copied
  out, as :class:`fccbf_jax.deploy.realtime.CStep` does).
"""

from __future__ import annotations

import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

VARIANTS = ("empty", "c_empty", "pytree", "flat_task", "flat_joint", "exported", "c_task", "c_joint", "numpy")


def _inputs(key, samples=256):
    import fccbf_jax as fj
    from fccbf_jax.apps.reproduce import _run

    sc = fj.paper_scenario("simulation")
    cfg, params = fj.CONTROLLERS[key], sc.params[key]
    tr = _run(sc.robot, params, sc.belief, sc.plant, sc.reference, sc.q0, sc.qd0, config=cfg, steps=sc.steps, dt=sc.dt)
    idx = np.linspace(0, sc.steps - 1, samples).astype(int)
    q, qd, f = (np.asarray(x)[idx] for x in (tr.q, tr.qd, tr.force))
    ts_fn = jax.jit(fj.task_state)
    tss = [jax.tree_util.tree_map(np.asarray, ts_fn(sc.robot, q[i], qd[i], sc.reference.orientation_frame))
           for i in range(samples)]
    return sc, cfg, params, q, qd, f, tss


def _callers(key, export_dir):
    """``{variant: (call(i) -> torque as NumPy)}`` cycling over recorded samples."""
    import fccbf_jax as fj
    from fccbf_jax.deploy.numpy_step import numpy_controller_init, numpy_controller_step, numpy_params
    from fccbf_jax.deploy.realtime import RealtimeController, flat_task_state, load_exported

    sc, cfg, params, q, qd, f, tss = _inputs(key)
    m = len(q)
    calls = {}

    joint = RealtimeController(params, sc.belief, cfg, sc.reference, robot=sc.robot, dt=sc.dt)
    task = RealtimeController(params, sc.belief, cfg, sc.reference, n_joints=6, dt=sc.dt)
    meas_joint = [joint.measurement(q[i], qd[i], f[i]) for i in range(m)]
    meas_task = [np.concatenate([flat_task_state(tss[i]), f[i]]) for i in range(m)]

    empty = jax.jit(lambda x: x).lower(jax.ShapeDtypeStruct((meas_task[0].size,), jnp.float64)).compile()
    calls["empty"] = lambda i: np.asarray(empty(meas_task[i % m]))

    step = jax.jit(lambda s, t, force: fj.controller_step(params, sc.belief, cfg, s, t, sc.reference, force, sc.dt))
    box = {"pytree": fj.controller_init(params, cfg, tss[0]), "task": task.init(tss[0]),
           "joint": joint.init(q[0], qd[0])}

    def pytree(i):
        box["pytree"], out = step(box["pytree"], tss[i % m], f[i % m])
        return np.asarray(out.tau)

    def flat_task(i):
        out, box["task"] = task(box["task"], meas_task[i % m])
        return np.asarray(out)

    def flat_joint(i):
        out, box["joint"] = joint(box["joint"], meas_joint[i % m])
        return np.asarray(out)

    calls.update(pytree=pytree, flat_task=flat_task, flat_joint=flat_joint)
    c_task, c_joint = task.compile_c(), joint.compile_c()
    box["c_task"], box["c_joint"] = c_task.init(tss[0]), c_joint.init(q[0], qd[0])
    meas_task_np = [np.ascontiguousarray(x, np.float64) for x in meas_task]

    def c_task_call(i):
        out, box["c_task"] = c_task(box["c_task"], meas_task_np[i % m])
        return out

    def c_joint_call(i):
        out, box["c_joint"] = c_joint(box["c_joint"], meas_joint[i % m])
        return out

    from fccbf_jax.jaxc.codegen import CFunction, jaxpr_to_c

    spec = jax.ShapeDtypeStruct((meas_task[0].size,), jnp.float64)
    ident = CFunction(jaxpr_to_c(jax.make_jaxpr(lambda x: x)(spec), "fccbf_empty", ("meas",), ("out",)),
                      "fccbf_empty", 1, 1).raw

    buf_in, buf_out = np.empty(meas_task[0].size), np.empty(meas_task[0].size)
    addr_in, addr_out = buf_in.ctypes.data, buf_out.ctypes.data

    def c_empty(i):  # what a CStep call does besides the arithmetic: copy in, call, copy out
        buf_in[:] = meas_task_np[i % m]
        ident(addr_in, addr_out)
        return buf_out.copy()

    calls.update(c_task=c_task_call, c_joint=c_joint_call, c_empty=c_empty)

    exported = load_exported(joint.export(export_dir / key))
    box["exported"] = exported.init(meas_joint[0])

    def exp(i):
        out, box["exported"] = exported.step(box["exported"], meas_joint[i % m])
        return np.asarray(out)

    calls["exported"] = exp
    np_p = numpy_params(params, sc.belief, sc.reference)
    box["numpy"] = numpy_controller_init(np_p, tss[0])

    def numpy_step(i):
        box["numpy"], out = numpy_controller_step(np_p, cfg, box["numpy"], tss[i % m], f[i % m], sc.dt)
        return out["tau"]

    calls["numpy"] = numpy_step
    return calls


def _timed(call, calls: int) -> np.ndarray:
    """``call(i)`` for ``i < calls`` after a warm-up of up to 2000 calls: each call's time (us)."""
    for i in range(min(2000, calls)):
        call(i)
    lat = np.empty(calls)
    clock = time.perf_counter_ns
    for i in range(calls):
        t = clock()
        call(i)
        lat[i] = (clock() - t) / 1e3
    return lat


def bench_latency(calls: int, log, keys=("fcscc", "fcscc_ndob")) -> dict:
    """Median / p99 / p99.9 / max over ``calls`` calls of every variant, FCSCC and NDOB-FCSCC."""
    from fccbf_jax.deploy.realtime import latency_stats

    res = {}
    with tempfile.TemporaryDirectory() as tmp:
        from pathlib import Path

        for key in keys:
            fns = _callers(key, Path(tmp))
            res[key] = {}
            for name in VARIANTS:
                res[key][name] = latency_stats(_timed(fns[name], calls))
                s = res[key][name]
                log(f"latency {key:<10s} {name:<10s}: median {s['median_us']:7.1f} us  p99 {s['p99_us']:7.1f}  "
                    f"p99.9 {s['p999_us']:7.1f}  max {s['max_us']:8.1f}")
    return res


def bench_paced(seconds: float, log, variants=(("fcscc_ndob", "empty"), ("fcscc_ndob", "c_empty"),
                                                ("fcscc_ndob", "flat_joint"), ("fcscc_ndob", "c_joint"),
                                                ("fcscc", "c_joint")), block: float = 1.0,
                spin: float = 3e-4) -> dict:
    """A 1 kHz loop paced by the wall clock for ``seconds`` per variant: missed deadlines and jitter.

    The variants take turns in blocks of ``block`` seconds (round robin until
    each has run ``seconds``), so that a burst of the machine's own noise (the
    hypervisor, another process) falls on all of them alike instead of on
    whichever ran at that minute. ``spin``: see
    :func:`fccbf_jax.deploy.realtime.paced_loop` (a period or more: never sleep).
    """
    from pathlib import Path

    from fccbf_jax.deploy.realtime import latency_stats, paced_loop

    ticks = int(round(block * 1000))
    rounds = max(1, int(round(seconds / block)))
    parts = {f"{key}/{name}": [] for key, name in variants}
    with tempfile.TemporaryDirectory() as tmp:
        cache = {}
        for key, name in variants:
            if key not in cache:
                cache[key] = _callers(key, Path(tmp))
            for i in range(2000):
                cache[key][name](i)
        for _ in range(rounds):
            for key, name in variants:
                parts[f"{key}/{name}"].append(paced_loop(cache[key][name], ticks=ticks, period=1e-3, spin=spin,
                                                         samples=True))
    res = {}
    for label, rs in parts.items():
        r = {"ticks": ticks * rounds, "calls": sum(x["calls"] for x in rs), "period_us": 1e3, "block_s": block,
             "spin_s": spin,
             **{c: sum(x[c] for x in rs) for c in ("missed", "skipped", "late_wakeups", "overruns")},
             "jitter": latency_stats(np.concatenate([x["jitter_us"] for x in rs])),
             "work": latency_stats(np.concatenate([x["work_us"] for x in rs]))}
        res[label] = r
        log(f"paced 1 kHz {label:<22s}: {r['ticks']} ticks, missed {r['missed']} ({r['late_wakeups']} late wake-ups, "
            f"{r['overruns']} overruns; skipped {r['skipped']}), jitter p99 {r['jitter']['p99_us']:.1f} us "
            f"max {r['jitter']['max_us']:.1f}, work p99 {r['work']['p99_us']:.1f} us max {r['work']['max_us']:.1f}")
    return res


def bench_latency_limits(calls: int, log) -> dict:
    """The Panda's generated C step (joint mode, FCSCC with the robust barrier told [100, 2000] N/m) on the
    states of its sec.-V-like run behind the ``franka`` loop (recorded with the robot clipping, which stays
    finite): ``ideal`` (a controller told nothing about its
    loop, the half-space's closed form only) beside ``torque_rate`` (told the loop's delay, libfranka's
    low-pass, the 1000 N m/s rate limit and the 87/12 N m torque limits, given the torque the loop reports it
    executes: the box QP,
    :func:`~fccbf_jax.control.qp.project_box_halfspace`) and ``franka`` (told all of the loop, its joint
    position and velocity limits too: :func:`~fccbf_jax.control.qp.project_limits`). Median / p99 /
    p99.9 / max over ``calls`` calls, and over the calls where the limits shaped the torque
    (``FILTER_LIMITED``, the QP's branch) alone."""
    import fccbf_jax as fj
    from fccbf_jax.apps.loop_options import told_config
    from fccbf_jax.apps.reproduce import _run
    from fccbf_jax.deploy.realtime import RealtimeController, latency_stats
    from fccbf_jax.sim.loop import loop_preset
    from fccbf_jax.status import FILTER_INEXACT, FILTER_LIMITED, HOLD

    sc = fj.paper_scenario("simulation", robot="panda")
    belief = sc.interval_belief(100.0, 2000.0)
    loop = loop_preset("franka", sc.robot.n_joints)
    base = fj.CONTROLLERS["fcscc"].replace(barrier="robust")
    params = sc.params["fcscc"]
    told = told_config(base, loop, robot=sc.robot)
    # the recorded states: the run behind the loop with the robot clipping (limits_in_filter=False), which
    # stays finite on this surface (told only the torque and rate limits, this sensor run diverges; a step
    # timed on non-finite states times NaN arithmetic), the same states for every row; the loop's joint reflex
    # off while recording (without the limits in the filter joint 6 passes its velocity limit at sample 20 and
    # the reflex would stop the arm: 2980 frozen states)
    tr = _run(sc.robot, params, belief, sc.plant, sc.reference, sc.q0, sc.qd0,
              config=told.replace(limits_in_filter=False), steps=sc.steps, dt=sc.dt,
              loop=loop.replace(joint_limits=False, joint_velocity_limit=None))
    q, qd, f = (np.asarray(x) for x in (tr.q, tr.qd, tr.force))
    applied = np.asarray(tr.applied)     # the franka loop reports the torque it executes (tau_J_d, with gravity)
    if not all(np.all(np.isfinite(x)) for x in (q, qd, f, applied)):
        raise RuntimeError("latency-limits: the recorded run is not finite; its states cannot be timed")
    m = len(q)
    res = {"robot": "panda", "scenario": "simulation", "loop": loop.to_dict(), "samples": m}
    no_joints = told.replace(joint_position_limits=None, joint_velocity_limit=None)
    for name, cfg in (("ideal", base), ("torque_rate", no_joints), ("franka", told)):
        ctrl = RealtimeController(params, belief, cfg, sc.reference, robot=sc.robot, dt=sc.dt)
        c = ctrl.compile_c()
        meas = [c.measurement(q[i], qd[i], f[i], applied_torque=applied[i] if cfg.reported_torque else None)
                for i in range(m)]
        # the states the step itself makes along the recorded measurements (its last command, its box)
        states, state = [], c.init(q[0], qd[0])
        limited, nonfinite = np.zeros(m, bool), np.zeros(m, bool)
        for i in range(m):
            states.append(state)
            out, state = c(state, meas[i])
            limited[i] = bool(int(out[ctrl.n]) & FILTER_LIMITED)
            nonfinite[i] = not np.all(np.isfinite(out[:ctrl.n])) or bool(int(out[ctrl.n]) & HOLD)
        # the C step against the compiled XLA step on every state: torques and status bits
        worst, bits_differ, apart, apart_inexact, differing = 0.0, 0, 0, 0, []
        for i in range(m):
            want, _ = (np.asarray(x) for x in ctrl(states[i], meas[i]))
            got, _ = c(states[i], meas[i])
            rel = float(np.abs(got[:ctrl.n] - want[:ctrl.n]).max() / (1 + np.abs(want[:ctrl.n]).max()))
            worst = max(worst, rel)
            if got[ctrl.n] != want[ctrl.n]:
                bits_differ += 1
                if len(differing) < 10:   # the sample, the C step's status bits, XLA's, and their torques' difference
                    differing.append({"sample": i, "c_status": int(got[ctrl.n]), "xla_status": int(want[ctrl.n]),
                                      "rel_torque_difference": rel})
            if rel > 1e-6:
                apart += 1
                apart_inexact += int(bool((int(got[ctrl.n]) | int(want[ctrl.n])) & FILTER_INEXACT))
        lat = _timed(lambda i: c(states[i % m], meas[i % m]), calls)
        which = limited[np.arange(calls) % m]
        entry = {"all": latency_stats(lat), "limited_fraction": float(limited.mean()),
                 "held_or_nonfinite_samples": int(nonfinite.sum()),
                 "c_vs_xla_max_rel_torque_difference": worst, "c_vs_xla_status_differences": bits_differ,
                 "c_vs_xla_states_checked": m, "c_vs_xla_states_apart": apart,
                 "c_vs_xla_states_apart_inexact": apart_inexact, "c_vs_xla_status_differing": differing}
        if which.any():
            entry["limited"] = latency_stats(lat[which])
        res[name] = entry
        s = entry["all"]
        log(f"latency panda C step, {name:<11s}: median {s['median_us']:6.1f} us  p99 {s['p99_us']:6.1f}  "
            f"p99.9 {s['p999_us']:6.1f}  max {s['max_us']:7.1f}  (limits shaped {100 * limited.mean():.1f} % of the "
            "samples" + (f"; those alone: median {entry['limited']['median_us']:.1f} p99 "
                         f"{entry['limited']['p99_us']:.1f} us)" if "limited" in entry else ")")
            + f"; C vs XLA on {m} states: torque {worst:.1e} relative, {apart} apart by over 1e-6 ({apart_inexact} of "
            f"them FILTER_INEXACT), {bits_differ} status differences")
    return res


def latency_markdown(lat: dict, paced: dict, limits: dict | None = None) -> list[str]:
    lines = []
    if lat:
        lines += ["", "Controller step called from NumPy (us; 1 kHz budget 1000 us; target for `flat_*` on the CPU: "
                  "p99 <= 50, p99.9 <= 100, or <= 1.5x the `empty` floor):", "",
                  "| controller | variant | median | p99 | p99.9 | max | p99 / empty p99 |", "|---|---|---|---|---|---|---|"]
        for key, vs in lat.items():
            floor = vs.get("empty", {}).get("p99_us")
            for name, s in vs.items():
                ratio = f"{s['p99_us'] / floor:.2f}" if floor else "-"
                lines.append(f"| {key} | {name} | {s['median_us']:.1f} | {s['p99_us']:.1f} | {s['p999_us']:.1f} | "
                             f"{s['max_us']:.1f} | {ratio} |")
    if paced:
        lines += ["", "Paced 1 kHz loop (sleep + spin to each millisecond tick; the variants take turns in blocks of "
                  "1 s; a late wake-up: a miss whose call started over half a period late):", "",
                  "| controller/variant | ticks | missed | late wake-ups | overruns | jitter p99 (us) "
                  "| jitter max (us) | work p99 (us) | work max (us) |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for name, r in paced.items():
            lines.append(f"| {name} | {r['ticks']} | {r['missed']} | {r.get('late_wakeups', '-')} | "
                         f"{r.get('overruns', '-')} | {r['jitter']['p99_us']:.1f} | "
                         f"{r['jitter']['max_us']:.1f} | {r['work']['p99_us']:.1f} | {r['work']['max_us']:.1f} |")
    if limits:
        lines += ["", f"The Panda's generated C step (joint mode, FCSCC, robust barrier), called on the {limits['samples']} "
                  "states of its sec.-V-like run behind the franka loop (recorded with the robot clipping, a finite "
                  "run): told nothing (ideal: the half-space's closed form), told the torque and rate limits "
                  "(torque_rate: the box QP) and told all of the franka loop (its joint position and velocity limits "
                  "too: the QP with joint rows); the QP runs where the closed form's torque breaks a told limit; "
                  "'limits shaped': a bound held with equality (us):", "",
                  "| controller told | samples | median | p99 | p99.9 | max | limits shaped | those: median | those: p99 "
                  "| C vs XLA (torque, rel.) | states apart (> 1e-6) | status differs |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for name in ("ideal", "torque_rate", "franka"):
            e = limits.get(name)
            if not e:
                continue
            a, lim = e["all"], e.get("limited")
            lines.append(f"| {name} | all | {a['median_us']:.1f} | {a['p99_us']:.1f} | {a['p999_us']:.1f} | "
                         f"{a['max_us']:.1f} | {100 * e['limited_fraction']:.1f} % | "
                         + (f"{lim['median_us']:.1f} | {lim['p99_us']:.1f} |" if lim else "- | - |")
                         + f" {e.get('c_vs_xla_max_rel_torque_difference', float('nan')):.1e} | "
                         + (f"{e['c_vs_xla_states_apart']} of {e['c_vs_xla_states_checked']} | "
                            if "c_vs_xla_states_apart" in e else "- | ")
                         + f"{e.get('c_vs_xla_status_differences', '-')} of {e.get('c_vs_xla_states_checked', '-')} |")
    return lines
