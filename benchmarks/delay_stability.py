"""Which gains take which actuation delay: the ``DELAY_UNTOLERATED`` bit's linear model against closed-loop
rollouts of the Puma, kept as a results file and rendered as the table of ``docs/real_loop.md``.

    python -m benchmarks.delay_stability run       # the rollouts (minutes: one compile per delay), then the file
    python -m benchmarks.delay_stability render    # the table from the file (benchmarks.doc_tables uses it)

Each case is the impedance law (told the delay, the command acting ``d`` samples late) for every ``d`` of
its range: whether the run diverges (``NONFINITE``) and when, the span of the contact force over its last
0.5 s (a ringing run converges slowly or not at all), the largest root of the model's polynomial
(:func:`fccbf_jax.control.delay.delayed_pd_polynomial`, the worst task axis, without the gain margin) and
whether the controller set the bit. Writes ``benchmarks/results/delay_stability.json`` with the machine,
the date and the commit. A benchmark measures and reports; it asserts nothing.
"""

from __future__ import annotations

import argparse
import datetime
import functools
import json
import time
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results" / "delay_stability.json"

#: (name, scenario, (M_d, D_d, K_d) or None for the scenario's own, surface stiffness N/m or None for the
#: scenario's, steps, delays). The first two: ``tests/test_loop.py``'s cases (the tool reaches the sec. VI
#: surface within their 0.4 s).
CASES = (
    ("vi-120", "experiment", (1.0, 120.0, 1e4), None, 400, range(0, 9)),
    ("vi-300", "experiment", (1.0, 300.0, 4e4), None, 400, range(0, 9)),
    ("secV-2000", "simulation", None, 2000.0, 3000, range(0, 7)),
)


def _largest_root(imp, k_env: float, dt: float, d: int) -> float:
    """The largest root modulus of the delayed PD polynomial over the six task axes (``k_env`` added to
    the translational ones), gains as they are (no margin)."""
    import numpy as np

    from fccbf_jax.control.delay import delayed_pd_polynomial

    m, dd, k = (np.asarray(x, float) for x in (imp.mass, imp.damping, imp.stiffness))
    worst = 0.0
    for axis in range(6):
        alpha = (k[axis] + (k_env if axis < 3 else 0.0)) / m[axis]
        c = np.array([float(x) for x in delayed_pd_polynomial(alpha, dd[axis] / m[axis], dt, d)])
        worst = max(worst, float(np.abs(np.roots(c[::-1])).max()))
    return worst


def run(progress=print) -> Path:
    import jax
    import jax.numpy as jnp
    import numpy as np

    jax.config.update("jax_enable_x64", True)
    import fccbf_jax as fj
    from fccbf_jax.sim.loop import LoopSpec
    from fccbf_jax.status import DELAY_UNTOLERATED, NONFINITE

    from .bench import commit_id, machine_info

    rollout = jax.jit(functools.partial(fj.rollout, engine="vmap"), static_argnames=fj.STATIC_ARGNAMES)
    t_all = time.perf_counter()
    cases = []
    for name, scenario, gains, k_surface, steps, delays in CASES:
        sc = fj.paper_scenario(scenario)
        p = sc.params["impedance"]
        if gains is not None:
            m, d_, k = gains
            p = p.replace(impedance=p.impedance.replace(mass=jnp.full(6, m), damping=jnp.full(6, d_),
                                                        stiffness=jnp.full(6, k)))
        plant = sc.plant if k_surface is None else sc.plant.replace(stiffness=sc.plant.stiffness.at[2].set(k_surface))
        dt = float(sc.dt)
        k_env = float(plant.normal_stiffness)
        n_tail = int(round(0.5 / dt)) if steps * dt >= 1.0 else 0      # a run of 1 s or more: its last 0.5 s
        rows = []
        for d in delays:
            t0 = time.perf_counter()
            cfg = fj.CONTROLLERS["impedance"].replace(actuation_delay=d)
            tr = rollout(sc.robot, p, sc.belief, plant, sc.reference, sc.q0, sc.qd0, config=cfg, steps=steps,
                         loop=LoopSpec(actuation_delay=d))
            bits = np.asarray(tr.status)
            bad = np.flatnonzero(bits & NONFINITE)
            force = np.asarray(tr.force_normal)
            tail = force[-n_tail:] if n_tail else None
            rows.append({
                "delay": d,
                "diverged": bool(bad.size),
                "diverged_at_s": float(bad[0] * dt) if bad.size else None,
                "force_peak_N": float(np.nanmax(force[:bad[0]] if bad.size else force, initial=0.0)),
                "force_span_last_0.5s_N": None if bad.size or tail is None else float(tail.max() - tail.min()),
                "model_largest_root": _largest_root(p.impedance, k_env, dt, d),
                "bit": bool(bits[0] & DELAY_UNTOLERATED),
                "seconds": time.perf_counter() - t0,
            })
            span = rows[-1]["force_span_last_0.5s_N"]
            progress(f"  {name} d={d}: " + ("diverges at %.3f s" % rows[-1]["diverged_at_s"] if bad.size else
                                          "converges" + ("" if span is None else f", span {span:.3g} N"))
                     + f", model root {rows[-1]['model_largest_root']:.4f}, bit {int(rows[-1]['bit'])}"
                     f" ({rows[-1]['seconds']:.1f} s)")
        imp = p.impedance
        cases.append({"name": name, "scenario": scenario, "steps": steps, "dt": dt,
                      "gains": [float(np.asarray(imp.mass)[0]), float(np.asarray(imp.damping)[0]),
                                float(np.asarray(imp.stiffness)[0])],
                      "surface_N_per_m": k_env, "surface_changed": k_surface is not None,
                      "belief_N_per_m": float(np.asarray(sc.belief.stiffness)),
                      "rows": rows})
    doc = {"command": "python -m benchmarks.delay_stability run", "cases": cases,
           "wall_s": time.perf_counter() - t_all, "machine": machine_info(), "commit": commit_id(),
           "date": datetime.date.today().isoformat()}
    RESULTS.write_text(json.dumps(doc, indent=1) + "\n")
    progress(f"wrote {RESULTS}")
    return RESULTS


def _ranges(ds) -> str:
    ds = list(ds)
    return "none" if not ds else ", ".join(str(d) for d in ds)


def render_lines() -> list[str]:
    from fccbf_jax.control.delay import DELAY_GAIN_MARGIN

    doc = json.loads(RESULTS.read_text())
    m = doc["machine"]
    lines = [f"`{doc['command']}` ({doc['wall_s']:.0f} s), {m['cpu']} ({m['cores']} cores), jax {m['jax']}, float64; "
             f"commit {doc['commit']}, {doc['date']}; `benchmarks/results/delay_stability.json`. The impedance "
             "law told its delay; 'rings': finite to the end but its force still spans over 1 N in the last "
             f"0.5 s (runs of 1 s or more); the model's root is the worst axis's, without the gain margin of {DELAY_GAIN_MARGIN}:", "",
             "| gains `M_d, D_d, K_d`, surface | rollout converges at d = | rings at d = (last 0.5 s span) | "
             "diverges at d = (when) | model: largest root > 1 from d = | the bit from d = |",
             "|---|---|---|---|---|---|"]
    for c in doc["cases"]:
        rows = c["rows"]
        m_, d_, k_ = c["gains"]
        where = (f"{'' if c['surface_changed'] else 'the scenario' + chr(39) + 's '}surface {c['surface_N_per_m']:g} N/m"
                 f" (believed {c['belief_N_per_m']:g})")
        label = f"{m_:g}, {d_:g}, {k_:g}, {where} ({c['scenario']}, {c['steps']} samples)"
        span = lambda r: r["force_span_last_0.5s_N"] or 0.0  # noqa: E731  (a short run: not measured)
        calm = [r["delay"] for r in rows if not r["diverged"] and span(r) <= 1.0]
        rings = [f"{r['delay']} ({span(r):.0f} N)" for r in rows if not r["diverged"] and span(r) > 1.0]
        div = [f"{r['delay']} ({r['diverged_at_s']:.3f} s)" for r in rows if r["diverged"]]
        unstable = next((r["delay"] for r in rows if r["model_largest_root"] >= 1.0), None)
        bit = next((r["delay"] for r in rows if r["bit"]), None)
        last = rows[-1]["delay"]
        lines.append(f"| {label} | {_ranges(calm)} | {_ranges(rings)} | {_ranges(div)} | "
                     f"{unstable if unstable is not None else f'none up to {last}'} | "
                     f"{bit if bit is not None else f'not set up to {last}'} |")
    return lines


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.delay_stability", description=__doc__.split("\n")[0])
    ap.add_argument("what", choices=("run", "render"))
    args = ap.parse_args(argv)
    if args.what == "run":
        run()
    print("\n".join(render_lines()))


if __name__ == "__main__":
    main()
