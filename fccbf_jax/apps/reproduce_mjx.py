"""``fccbf-jax mjx``: the controllers on MuJoCo MJX plants (issue 4's report).

1. (a) Puma 560 on MJX with the paper's spring applied as an external force,
   against the analytic plant (same inertia values): peak and final force.
2. (b) Puma 560 on MJX with MuJoCo's own soft contact (calibrated, see
   :mod:`fccbf_jax.apps.mjx_scenarios`): peak force against F_max.
3. The UR5e-like arm (MJCF generated from its published table) on MJX.
4. A vmapped MJX batch over the spring stiffness, and the gradient of the peak
   force with respect to a gain through an MJX rollout: forward mode and
   reverse mode against central finite differences.
"""

from __future__ import annotations

import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from ..control.belief import exact_belief
from ..files import save_figure_atomic, write_text_atomic
from ..sim.mjx_plant import load_mjcf, mjx_rollout
from .mjx_scenarios import UR5E_MJCF, puma_mjx, ur5e_scenario
from .reproduce import _run, prepare_output_dir
from ..scenarios import CONTROLLERS

__all__ = ["run_mjx", "run_mjx_arm"]

_mjx_run = jax.jit(mjx_rollout, static_argnames=("config", "steps", "contact", "remat", "loop"))


def _rel_diff(x, ref):
    """``|x - ref| / |ref|``; 0 where both are 0, None where only the reference is (a run that ends out of
    contact: no relative figure)."""
    if ref == 0:
        return 0.0 if x == 0 else None
    return abs(x - ref) / abs(ref)


def _peaks(tr, n=None):
    """Peak and final contact force; whether the pose stayed finite (``finite``), and whether the run
    diverged (a non-finite pose or the ``NONFINITE`` bit, after which the loop holds the arm): then when it
    first did (``diverged_at_s``) and the peak before."""
    from ..status import NONFINITE

    f = np.asarray(tr.force_normal, dtype=float)
    pose = np.asarray(tr.pose, dtype=float)
    nonfinite_pose = ~np.all(np.isfinite(pose.reshape(len(pose), -1)), axis=1)
    bad = nonfinite_pose | ((np.asarray(tr.status) & NONFINITE) != 0)
    out = {"peak_force_N": float(np.nanmax(f)), "final_force_N": float(f[-1]),
           "finite": not bool(nonfinite_pose.any()), "diverged": bool(bad.any())}
    if bad.any():
        k = int(np.argmax(bad))
        out["diverged_at_s"] = float(np.asarray(tr.time)[k])
        out["peak_before_divergence_N"] = float(np.nanmax(f[:k], initial=0.0))
    return out


def run_mjx(out, force=False, steps=3000, progress=print, barrier="paper", interval=(100.0, 1000.0), loop=None,
            untold=False) -> dict:
    """``barrier``: the FCSCC runs' barrier. With ``"robust"`` the controllers
    are told only ``interval`` (N/m) for the Puma's surfaces (case (a)'s
    analytic comparison uses the same belief). ``loop``: the robot's loop
    (:class:`~fccbf_jax.sim.loop.LoopSpec`, default the ideal one) that every
    plant runs behind, MJX and analytic alike, told to every controller unless
    ``untold`` (:func:`~fccbf_jax.apps.loop_options.told_config`)."""
    from .loop_options import loop_record, told_config

    out = prepare_output_dir(out, force)
    res = {"steps": steps, "barrier": barrier, "belief_interval_N_per_m": list(interval) if barrier != "paper" else None,
           "loop": loop_record(loop, untold)}
    trajs = {}
    def controllers_for(robot):   # told the loop, the joint limits it names from this arm's model
        return {k: told_config(c if not c.safety_filter else c.replace(barrier=barrier), loop, untold, robot=robot)
                for k, c in CONTROLLERS.items()}

    def belief_of(scenario):
        return scenario.belief if barrier == "paper" else scenario.interval_belief(*interval)

    # (a) spring as an external force
    sc, arm, xml, _ = puma_mjx("simulation", "spring")
    marm, _ = load_mjcf(xml)
    controllers = controllers_for(arm)
    res["a_spring"] = {}
    for key, cfg in controllers.items():
        t = time.perf_counter()
        tm = _mjx_run(marm, sc.params[key], belief_of(sc), sc.reference, sc.q0, sc.qd0, config=cfg, steps=steps,
                      contact="spring", spring=sc.plant, loop=loop)
        ta = _run(arm, sc.params[key], belief_of(sc), sc.plant, sc.reference, sc.q0, sc.qd0, config=cfg, steps=steps,
                  loop=loop)
        pm, pa = _peaks(tm), _peaks(ta)
        res["a_spring"][key] = {"mjx": pm, "analytic": pa,
                                "peak_rel_diff": _rel_diff(pm["peak_force_N"], pa["peak_force_N"]),
                                "final_rel_diff": _rel_diff(pm["final_force_N"], pa["final_force_N"]),
                                "wall_s": time.perf_counter() - t}
        trajs[f"a/{key}"] = tm
        progress(f"  (a) {key:<11s} MJX peak {pm['peak_force_N']:.4f} N final {pm['final_force_N']:.4f} N | "
                 f"analytic {pa['peak_force_N']:.4f} / {pa['final_force_N']:.4f} N")
        if key == "fcscc":
            q_cal = np.asarray(ta.q)[-1]

    # (b) MuJoCo's own contact
    sc_b, _, xml_b, info = puma_mjx("simulation", "mujoco", q_cal=q_cal)
    marm_b, _ = load_mjcf(xml_b)
    res["b_mujoco_contact"] = {"calibration": info, "force_max_N": sc_b.force_max}
    for key, cfg in controllers.items():
        tm = _mjx_run(marm_b, sc_b.params[key], belief_of(sc_b), sc_b.reference, sc_b.q0, sc_b.qd0, config=cfg,
                      steps=steps, contact="mujoco", loop=loop)
        p = _peaks(tm)
        depth = float(sc_b.plant.origin[2]) - float(np.asarray(tm.pose)[-1, 2])
        p["measured_stiffness_N_per_m"] = p["final_force_N"] / depth if depth > 0 else None
        p["peak_over_fmax"] = p["peak_force_N"] / sc_b.force_max
        res["b_mujoco_contact"][key] = p
        trajs[f"b/{key}"] = tm
        progress(f"  (b) {key:<11s} MJX+MuJoCo contact peak {p['peak_force_N']:.3f} N (F_max {sc_b.force_max:g}), "
                 f"final {p['final_force_N']:.3f} N, stiffness at the end {p['measured_stiffness_N_per_m']}")

    # the second arm
    ur = ur5e_scenario()
    marm_u, _ = load_mjcf(UR5E_MJCF, "tool")
    res["ur5e"] = {"force_max_N": ur.force_max}
    for key in ("impedance", "fcscc"):
        ur_belief = ur.belief if barrier == "paper" else ur.interval_belief(200.0, 2000.0)
        tm = _mjx_run(marm_u, ur.params[key], ur_belief, ur.reference, ur.q0, ur.qd0, config=controllers_for(ur.robot)[key],
                      steps=ur.steps, contact="spring", spring=ur.plant, loop=loop)
        res["ur5e"][key] = _peaks(tm)
        trajs[f"ur5e/{key}"] = tm
        progress(f"  UR5e {key:<10s} MJX peak {res['ur5e'][key]['peak_force_N']:.4f} N (F_max {ur.force_max:g})")

    if barrier != "paper" or loop is not None:  # the batch and gradient checks below are the paper barrier's
        # on the ideal loop (issue 4's report)
        write_text_atomic(out / "mjx_summary.json", json.dumps(res, indent=2) + "\n")
        _plot(trajs, sc.force_max, sc_b.force_max, ur.force_max, out / "mjx_forces.png")
        return res

    # batch over stiffness and gradients through a short MJX rollout
    short = 300
    cfg = CONTROLLERS["fcscc"]

    def peak(k_d, k_env):
        p = sc.params["fcscc"]
        p = p.replace(impedance=p.impedance.replace(stiffness=jnp.full(6, k_d)))
        plant = sc.plant.replace(stiffness=jnp.stack([0 * k_env, 0 * k_env, k_env]))
        tr = mjx_rollout(marm, p, exact_belief(plant), sc.reference, sc.q0, sc.qd0, config=cfg, steps=short,
                         contact="spring", spring=plant)
        return jnp.max(tr.force_normal) + jnp.mean(tr.force_normal)

    ks = jnp.asarray([150.0, 250.0, 400.0, 800.0])
    t = time.perf_counter()
    batch = jax.jit(jax.vmap(lambda k: peak(200.0, k)))(ks)
    res["batch"] = {"stiffness": ks.tolist(), "cost": np.asarray(batch).tolist(), "wall_s": time.perf_counter() - t}
    kd = 200.0
    fwd = jax.jit(lambda x: jax.jvp(lambda y: peak(y, 250.0), (x,), (1.0,))[1])(kd)
    f = jax.jit(lambda x: peak(x, 250.0))
    eps = 1e-3
    fd = (f(kd + eps) - f(kd - eps)) / (2 * eps)
    grad = {"forward_mode": float(fwd), "central_fd": float(fd)}
    try:
        grad["reverse_mode"] = float(jax.jit(jax.grad(lambda y: peak(y, 250.0)))(kd))
    except Exception as exc:  # report what fails
        grad["reverse_mode"] = f"failed: {type(exc).__name__}"
    res["gradient_dcost_dKd"] = grad
    progress(f"  batch over K_env {ks.tolist()}: cost {np.round(np.asarray(batch), 3).tolist()}")
    progress(f"  d cost / d K_d through {short} MJX steps: forward {grad['forward_mode']:.6g}, "
             f"reverse {grad['reverse_mode']}, central FD {grad['central_fd']:.6g}")

    write_text_atomic(out / "mjx_summary.json", json.dumps(res, indent=2) + "\n")
    _plot(trajs, sc.force_max, sc_b.force_max, ur.force_max, out / "mjx_forces.png")
    return res


def _plot(trajs, fmax_a, fmax_b, fmax_u, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    for ax, (tag, fmax, title) in zip(axes, (("a", fmax_a, "(a) MJX, spring as external force"),
                                              ("b", fmax_b, "(b) MJX, MuJoCo soft contact"),
                                              ("ur5e", fmax_u, "UR5e on MJX (spring)"))):
        for name, tr in trajs.items():
            if name.startswith(tag + "/"):
                f = np.asarray(tr.force_normal, dtype=float)
                bad = ~np.isfinite(f) | (np.abs(f) > 10 * fmax)
                label = name.split("/")[1]
                if bad.any():
                    label += f" (diverges at {float(tr.time[np.argmax(bad)]):.2f} s)"
                    f = np.where(np.maximum.accumulate(bad), np.nan, f)
                ax.plot(tr.time, f, label=label)
        ax.axhline(fmax, color="k", ls=":", lw=1)
        ax.set_ylim(-0.1 * fmax, 3 * fmax)
        ax.set(title=title, xlabel="time (s)", ylabel="contact force (N)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure_atomic(fig, path, dpi=110)
    plt.close(fig)


def check_mjx_arm(robot: str, tool: str | None = None):
    """``(tree, URDF path, MuJoCo model, scenario)`` of a URDF arm for :func:`run_mjx_arm`, or a
    ValidationError that names what is wrong (the arm, its tool, its start pose, MuJoCo's compile)."""
    from ..robots.registry import load_robot, urdf_path
    from ..robots.urdf import mujoco_model
    from ..validation import ValidationError
    from ..scenarios import paper_scenario

    tree = load_robot(robot, tool)
    path = robot if str(robot).endswith(".urdf") else urdf_path(robot)
    with open(path, encoding="utf-8") as fh:
        text = fh.read()
    sc = paper_scenario("simulation", robot=tree)
    try:
        model = mujoco_model(text, tree, timestep=sc.dt)
    except ValidationError:
        raise
    except Exception as exc:       # MuJoCo's compiler refused the model
        raise ValidationError(f"--robot {robot}: MuJoCo cannot compile this URDF ({str(exc)[:300]})") from None
    return tree, path, model, sc


def run_mjx_arm(robot: str, out, force=False, steps=3000, progress=print, urdf: str | None = None,
                tool: str | None = None, barrier: str = "paper", interval=(100.0, 1000.0), loop=None,
                untold=False) -> dict:
    """A URDF arm (``robot``: a packaged name or a ``.urdf`` file) on MJX compiled from the same URDF,
    against the analytic plant of :mod:`fccbf_jax.robots.tree`, sec. V-like task, the paper's spring
    contact: peak and final force of each controller on both plants. ``barrier``: the FCSCC runs'
    barrier; the paper's is told the true stiffness, the robust one only ``interval`` (N/m). ``loop``,
    ``untold``: as in :func:`run_mjx`."""
    from ..sim.mjx_plant import mjx_arm
    from .loop_options import loop_record, told_config

    out = prepare_output_dir(out, force)
    tree, path, model, sc = check_mjx_arm(robot, tool)
    marm, _ = mjx_arm(model)
    belief = sc.belief if barrier == "paper" else sc.interval_belief(*interval)
    res = {"robot": tree.name, "urdf": str(path), "tool": tree.tool_name, "n_joints": tree.n_joints, "steps": steps,
           "barrier": barrier,
           "belief": ("the true stiffness (exact)" if barrier == "paper" else
                      f"the robust barrier told K in [{interval[0]:g}, {interval[1]:g}] N/m"),
           "force_max_N": sc.force_max, "loop": loop_record(loop, untold), "runs": {}}
    trajs = {}
    for key, cfg in CONTROLLERS.items():
        cfg = told_config(cfg if not cfg.safety_filter else cfg.replace(barrier=barrier), loop, untold,
                          robot=sc.robot)
        t = time.perf_counter()
        tm = _mjx_run(marm, sc.params[key], belief, sc.reference, sc.q0, sc.qd0, config=cfg, steps=steps,
                      contact="spring", spring=sc.plant, loop=loop)
        ta = _run(sc.robot, sc.params[key], belief, sc.plant, sc.reference, sc.q0, sc.qd0, config=cfg,
                  steps=steps, loop=loop)
        pm, pa = _peaks(tm), _peaks(ta)
        res["runs"][key] = {"mjx": pm, "analytic": pa,
                            "peak_rel_diff": _rel_diff(pm["peak_force_N"], pa["peak_force_N"]),
                            "final_abs_diff_N": abs(pm["final_force_N"] - pa["final_force_N"]),
                            "status_bits": int(np.bitwise_or.reduce(np.asarray(ta.status))),
                            "wall_s": time.perf_counter() - t}
        trajs[key] = (ta, tm)
        progress(f"  {tree.name} {key:<11s} MJX peak {pm['peak_force_N']:.4f} N final {pm['final_force_N']:.4f} N | "
                 f"analytic {pa['peak_force_N']:.4f} / {pa['final_force_N']:.4f} N")
    write_text_atomic(out / "mjx_summary.json", json.dumps(res, indent=2) + "\n")
    _plot_arm(trajs, sc.force_max, tree.name, out / "mjx_forces.png", barrier)
    return res


def _plot_arm(trajs, f_max, name, path, barrier="paper"):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    for (key, (ta, tm)), color in zip(trajs.items(), ("tab:blue", "tab:red", "tab:green")):
        t = np.asarray(ta.time)
        ax.plot(t, np.asarray(ta.force_normal), color=color, label=f"{key} (analytic plant)")
        ax.plot(np.asarray(tm.time), np.asarray(tm.force_normal), color=color, ls="--", lw=1.0,
                label=f"{key} (MJX, same URDF)")
    ax.axhline(f_max, color="k", ls=":", lw=0.8, label="$F_{max}$")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("contact force (N)")
    told = "the paper's barrier told the true K" if barrier == "paper" else "the robust barrier told an interval"
    ax.set_title(f"{name}: analytic vs MJX plant, sec. V-like task, {told}", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    save_figure_atomic(fig, path, dpi=120)
