"""The controller in a real-time 1 kHz loop against MuJoCo's C engine.

MuJoCo (the ``mujoco`` Python bindings, not MJX) simulates the Puma 560
pressing on a spring surface; the controller is the AOT-compiled flat step of
:class:`fccbf_jax.RealtimeController` (or, with ``--exported``, the same step
exported with ``jax.export`` and run through the jax-only loader; with
``--c-step``, the step generated as C and compiled with ``cc``), called once
per millisecond of wall-clock time, with the force sensor's noise. The
controller uses the library's DH model of the arm; MuJoCo is the plant. If a
tick is missed, the plant still advances with the last torque, as a real
robot would. This is how to check the controller before a robot::

    python examples/realtime_mujoco.py                        # 10 s, viewer if a display exists
    python examples/realtime_mujoco.py --headless --seconds 3 --stiffness 800

By default the controller does not know the surface: the robust barrier is
told only ``K in [100, 1000]`` N/m (``--barrier paper`` is told the true
stiffness instead, said in the output). It prints deadline misses, jitter and
the force statistics and saves ``force.png`` and ``summary.json`` in ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="wall-clock seconds at 1 kHz (default: %(default)s)")
    ap.add_argument("--controller", choices=("fcscc", "fcscc_ndob"), default="fcscc_ndob")
    ap.add_argument("--barrier", choices=("robust", "paper"), default="robust")
    ap.add_argument("--stiffness", type=float, default=250.0, help="true surface stiffness N/m (default: %(default)s)")
    ap.add_argument("--belief", type=float, nargs=2, default=(100.0, 1000.0), metavar=("K_LOW", "K_HIGH"),
                    help="stiffness interval told to the robust barrier (default: 100 1000)")
    ap.add_argument("--noise", type=float, default=0.1, help="force-sensor noise std N (default: %(default)s)")
    ap.add_argument("--exported", action="store_true", help="run the jax.export artifact through its jax-only loader")
    ap.add_argument("--c-step", action="store_true",
                    help="run the step generated as C (RealtimeController.compile_c; needs a C compiler)")
    ap.add_argument("--headless", action="store_true", help="no viewer even if a display exists")
    ap.add_argument("--no-pace", action="store_true",
                    help="run the same closed loop as fast as possible (no wall clock: no missed ticks)")
    ap.add_argument("--out", default="fccbf-out/realtime", help="folder for force.png and summary.json")
    ap.add_argument("--force", action="store_true", help="write into an existing non-empty --out")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)
    import fccbf_jax as fj
    from fccbf_jax.files import OutputFolder

    try:
        if not (args.seconds > 0 and args.stiffness > 0 and args.noise >= 0 and 0 < args.belief[0] <= args.belief[1]):
            raise fj.ValidationError("--seconds, --stiffness > 0, --noise >= 0 and 0 < K_LOW <= K_HIGH are required")
        try:
            import mujoco
        except ImportError:
            raise fj.ValidationError("this example needs the mujoco package (pip install -e '.[mjx]')") from None
        claim = OutputFolder(args.out, args.force)
    except (fj.ValidationError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    with claim as out:
        return _run(args, out, mujoco)


def _run(args, out, mujoco) -> int:
    import numpy as np

    import fccbf_jax as fj
    from fccbf_jax.files import save_figure_atomic, write_text_atomic
    from fccbf_jax.robots.mjcf import arm_to_mjcf, mujoco_compatible
    from fccbf_jax.deploy.realtime import RealtimeController, load_exported, paced_loop
    from fccbf_jax.control.robust import default_force_margin

    sc = fj.paper_scenario("simulation")
    plant = sc.plant.replace(stiffness=sc.plant.stiffness.at[2].set(args.stiffness))
    cfg = fj.CONTROLLERS[args.controller].replace(barrier=args.barrier, singular_damping=0.05)
    params = sc.params[args.controller]
    if args.barrier == "robust":
        belief = sc.interval_belief(*args.belief, stiffness=float(np.sqrt(args.belief[0] * args.belief[1])))
        margin = default_force_margin(cfg.force_source, args.noise, 0.0)
        params = params.replace(barrier=params.barrier.replace(force_margin=margin))
        told = f"robust barrier, told only K in [{args.belief[0]:g}, {args.belief[1]:g}] N/m"
    else:
        belief = fj.exact_belief(plant)
        told = f"paper barrier, TOLD THE TRUE STIFFNESS {args.stiffness:g} N/m"
    t = time.perf_counter()
    ctrl = RealtimeController(params, belief, cfg, sc.reference, robot=sc.robot, dt=sc.dt)
    if args.exported and args.c_step:
        print("error: --exported and --c-step: choose one", file=sys.stderr)
        return 2
    if args.c_step:
        cstep = ctrl.compile_c()
        init = lambda meas: cstep.init(meas[:6], meas[6:12])  # noqa: E731
        step = cstep
    elif args.exported:
        import tempfile

        exported = load_exported(ctrl.export(tempfile.mkdtemp(prefix="fccbf-export-") + "/step"))
        init, step = exported.init, exported.step
    else:
        init = lambda meas: ctrl.init(meas[:6], meas[6:12])  # noqa: E731
        step = ctrl
    how = "generated C" if args.c_step else ("exported" if args.exported else "AOT")
    print(f"compiled the controller in {time.perf_counter() - t:.1f} s ({how}); "
          f"{args.controller}, {told}; true surface {args.stiffness:g} N/m, sensor noise {args.noise:g} N")

    m = mujoco.MjModel.from_xml_string(arm_to_mjcf(mujoco_compatible(sc.robot), timestep=sc.dt,
                                                   floor_z=float(np.asarray(sc.plant.origin)[2])))
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(sc.q0)
    d.qvel[:] = np.asarray(sc.qd0)
    n_c, p_e, k_env = np.asarray(plant.normal), np.asarray(plant.origin), float(args.stiffness)
    jp = np.zeros((3, m.nv))
    rng = np.random.default_rng(args.seed)
    ticks = int(round(args.seconds * 1000))
    rec = {"force": np.full(ticks, np.nan), "used": np.full(ticks, np.nan), "status": np.zeros(ticks, np.int64)}
    loop = {"state": init(np.concatenate([d.qpos, d.qvel, np.zeros(3)])), "tau": np.zeros(m.nv), "k": 0}

    fields = RealtimeController.out_fields(m.nv)

    def sense():
        """Forward kinematics at the current state: the spring force the robot applies on the surface."""
        mujoco.mj_forward(m, d)
        mujoco.mj_jacSite(m, d, jp, None, 0)
        return k_env * max(float(n_c @ (d.site_xpos[0] - p_e)), 0.0) * n_c

    def advance(tau, force):
        d.qfrc_applied[:] = tau - jp.T @ force
        mujoco.mj_step(m, d)

    def tick(k):
        # the plant advances over ticks the controller missed, with the held torque
        while loop["k"] < k:
            advance(loop["tau"], sense())
            loop["k"] += 1
        force = sense()
        sensed = force + rng.normal(0.0, args.noise, 3)
        out, loop["state"] = step(loop["state"], np.concatenate([d.qpos, d.qvel, sensed]))
        out = np.asarray(out)
        loop["tau"] = out[fields["tau"]]
        rec["force"][k] = float(n_c @ force)
        rec["used"][k] = float(n_c @ out[fields["force"]])
        rec["status"][k] = int(out[fields["status"]])
        advance(loop["tau"], force)
        loop["k"] = k + 1
        if viewer is not None and k % 33 == 0:
            viewer.sync()

    viewer = None
    if not args.headless and os.environ.get("DISPLAY"):
        import mujoco.viewer

        viewer = mujoco.viewer.launch_passive(m, d)
    try:
        if args.no_pace:
            t0 = time.perf_counter()
            for k in range(ticks):
                tick(k)
            stats = {"calls": ticks, "missed": 0, "skipped": 0, "paced": False,
                     "wall_s": time.perf_counter() - t0}
            print(f"unpaced: {ticks} ticks in {stats['wall_s']:.2f} s")
        else:
            stats = paced_loop(tick, ticks=ticks, period=sc.dt)
    finally:
        if viewer is not None:
            viewer.close()

    f = rec["force"]
    fmax = sc.force_max
    seen = fj.describe_status(np.bitwise_or.reduce(rec["status"]))
    summary = {
        "controller": args.controller, "barrier": args.barrier, "told": told, "true_stiffness": args.stiffness,
        "noise_std": args.noise, "exported": args.exported, "c_step": args.c_step, "seconds": args.seconds,
        "ticks": ticks, "calls": stats["calls"], "missed_deadlines": stats["missed"], "skipped_ticks": stats["skipped"],
        "jitter_us": stats.get("jitter"), "work_us": stats.get("work"), "paced": not args.no_pace,
        "force_max_N": fmax, "peak_force_N": float(np.nanmax(f)), "peak_over_fmax": float(np.nanmax(f) / fmax),
        "final_force_N": float(f[~np.isnan(f)][-1]),
        "mean_force_last_s_N": float(np.nanmean(f[-1000:])) if ticks >= 1000 else None,
        "status_seen": seen,
    }
    write_text_atomic(out / "summary.json", json.dumps(summary, indent=2))
    if not args.no_pace:
        print(f"{stats['calls']} controller calls in {ticks} ticks: {stats['missed']} missed deadlines "
              f"({stats['skipped']} ticks skipped), jitter p99 {stats['jitter']['p99_us']:.1f} us, "
              f"step+plant p99 {stats['work']['p99_us']:.1f} us")
    print(f"force: peak {summary['peak_force_N']:.3f} N ({summary['peak_over_fmax']:.4f} F_max), "
          f"final {summary['final_force_N']:.3f} N (F_d = {sc.force_desired:g}); status bits seen: {seen}")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.2))
    tt = np.arange(ticks) * sc.dt
    ax.plot(tt, f, label="true contact force")
    ax.plot(tt, rec["used"], lw=0.6, alpha=0.7, label="force the controller used")
    ax.axhline(fmax, color="k", ls="--", lw=0.8, label="F_max")
    ax.set_xlabel("wall-clock time (s)")
    ax.set_ylabel("normal force (N)")
    ax.set_title(f"MuJoCo at 1 kHz real time: {args.controller}, {told}", fontsize=8)
    ax.legend(fontsize=7)
    fig.tight_layout()
    save_figure_atomic(fig, out / "force.png", dpi=120)
    print(f"wrote {out / 'force.png'} and {out / 'summary.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
