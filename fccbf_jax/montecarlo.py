"""Batched Monte Carlo over contact conditions (``fccbf-jax montecarlo``).

Draws held-out plant stiffnesses, optionally a stiffness the controller
believes that differs from the plant's and force-sensor noise, rolls every
candidate gain set out on the *same* draws in one compiled vmapped call per
chunk, and reports per candidate: divergent runs, peak force mean / 95th
percentile / max, the probability of exceeding ``F_max`` (and ``1.02 F_max``),
the CVaR of the overshoot ``peak - F_max``, and the force-tracking error
(integrated ``|F - F_d|`` from first contact, :func:`~fccbf_jax.metrics.rollout_measures`).
"""

from __future__ import annotations

import time
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from .batch import StiffnessDistribution, batch_measures, batch_rollout, contact_batch, mismatched_stiffness

__all__ = ["draw_conditions", "evaluate", "statistics", "monte_carlo", "format_table", "plot_monte_carlo"]

TRACE_EVERY = 10  # keep every 10th force sample of the traced runs (10 ms at 1 kHz)


@partial(jax.jit, static_argnames=("config", "steps", "n_traces"))
def _evaluate_chunk(robot, params, batch, q0, qd0, noise, dt, *, config, steps, n_traces):
    traj = batch_rollout(robot, params, batch, q0, qd0, config=config, steps=steps, force_noise=noise, dt=dt)
    meas = batch_measures(traj, batch, params.barrier.force_max, dt)
    return meas, traj.force_normal[:n_traces, ::TRACE_EVERY]


def check_draws(n, noise_std=0.0, mismatch=0.0):
    """Refuse ``n < 1``, ``noise_std < 0`` or ``mismatch`` outside ``[0, 1)``."""
    from .validation import ValidationError

    if int(n) < 1:
        raise ValidationError(f"n (runs): accepted range is >= 1, got {n}")
    if noise_std < 0:
        raise ValidationError(f"noise_std (N): accepted range is >= 0, got {noise_std}")
    if not (0.0 <= mismatch < 1.0):
        raise ValidationError(f"stiffness mismatch (relative): accepted range is 0 <= m < 1, got {mismatch}")


def draw_conditions(n, *, seed=12345, distribution=None, mismatch=0.0, noise_std=0.0, steps=3000, dtype=None):
    """Held-out draws: ``(plant_k, model_k, noise or None)`` as NumPy/JAX arrays."""
    check_draws(n, noise_std, mismatch)
    distribution = distribution or StiffnessDistribution()
    dtype = dtype or jnp.result_type(float)
    k1, k2, k3 = jax.random.split(jax.random.key(seed), 3)
    k = distribution.sample(k1, n, dtype)
    km = mismatched_stiffness(k2, k, mismatch) if mismatch > 0 else k
    noise = None
    if noise_std > 0:
        noise = noise_std * jax.random.normal(k3, (int(n), int(steps), 3), dtype)
    return k, km, noise


def evaluate(scenario, params, config, plant_k, model_k=None, noise=None, *, reference="per_stiffness",
             steps=None, chunk=256, n_traces=24, progress=None):
    """Measures of ``params`` on the given conditions, in chunks of ``chunk``.

    Returns ``(measures as dict of NumPy arrays, force traces (n_traces, steps // 10))``.
    """
    from .validation import check_controller_params

    check_controller_params(params.replace(env_model=scenario.plant), scenario.robot.n_joints)
    steps = int(steps or scenario.steps)
    plant_k = jnp.asarray(plant_k)
    model_k = plant_k if model_k is None else jnp.asarray(model_k)
    n = int(plant_k.shape[0])
    chunk = max(1, min(int(chunk), n))
    n_traces = min(int(n_traces), chunk)
    out, traces = [], None
    for start in range(0, n, chunk):
        stop = min(start + chunk, n)
        # pad the last chunk to the chunk size (same shapes: no second compile)
        idx = np.minimum(np.arange(start, start + chunk), n - 1)
        batch = contact_batch(scenario, plant_k[idx], model_stiffness=model_k[idx], reference=reference)
        nz = None if noise is None else noise[idx]
        t0 = time.perf_counter()
        m, tr = _evaluate_chunk(scenario.robot, params, batch, scenario.q0, scenario.qd0, nz, scenario.dt,
                                config=config, steps=steps, n_traces=n_traces)
        m = jax.tree_util.tree_map(lambda x: np.asarray(x)[: stop - start], jax.block_until_ready(m))
        out.append(m)
        if traces is None:
            traces = np.asarray(tr)[: stop - start]
        if progress:
            progress(f"  runs {stop}/{n} ({time.perf_counter() - t0:.1f} s)")
    meas = {k: np.concatenate([getattr(m, k) for m in out]) for k in out[0]._fields}
    meas["plant_stiffness"] = np.asarray(plant_k)
    meas["model_stiffness"] = np.asarray(model_k)
    return meas, traces


def statistics(meas: dict, force_max: float, alpha: float = 0.95, mask=None) -> dict:
    """Aggregate figures of one candidate; ``mask`` restricts the tracking error
    to some runs (e.g. where a baseline did not diverge)."""
    div = meas["diverged"].astype(bool)
    ok = ~div
    peak = meas["peak_force"][ok]
    over = peak - force_max
    res = {"runs": int(div.size), "divergent": int(div.sum())}
    if peak.size:
        tail = np.sort(over)[int(np.floor(alpha * over.size)):]
        res.update({
            "peak_mean_N": float(peak.mean()),
            "peak_p95_N": float(np.percentile(peak, 95)),
            "peak_max_N": float(peak.max()),
            "p_exceed_fmax": float(np.mean(peak > force_max)),
            "p_exceed_1.02fmax": float(np.mean(peak > 1.02 * force_max)),
            f"cvar{int(alpha * 100)}_overshoot_N": float(tail.mean()) if tail.size else float(over.max()),
        })
    sel = ok if mask is None else (ok & mask)
    res["tracking_runs"] = int(sel.sum())
    if sel.any():
        res["tracking_iae_mean_Ns"] = float(meas["tracking_abs"][sel].mean())
        res["tracking_iae_max_Ns"] = float(meas["tracking_abs"][sel].max())
        st = meas["settling_time"][sel]
        res["settling_median_s"] = float(np.median(st)) if np.isfinite(np.median(st)) else None
        res["unsettled_runs"] = int(np.sum(~np.isfinite(st)))
    return res


def monte_carlo(scenario, candidates: dict, n: int, *, seed=12345, distribution=None, mismatch=0.0,
                noise_std=0.0, reference="per_stiffness", steps=None, chunk=256, progress=print) -> dict:
    """Every candidate ``name -> (params, config)`` on the same ``n`` held-out draws.

    The tracking error of every candidate is averaged over the runs where
    *no* candidate diverged, so the figures compare like with like.
    """
    steps = int(steps or scenario.steps)
    k, km, noise = draw_conditions(n, seed=seed, distribution=distribution, mismatch=mismatch,
                                   noise_std=noise_std, steps=steps, dtype=scenario.q0.dtype)
    per, traces = {}, {}
    for name, (params, config) in candidates.items():
        if progress:
            progress(f"[{name}] {n} rollouts of {steps} steps")
        per[name], traces[name] = evaluate(scenario, params, config, k, km, noise, reference=reference,
                                           steps=steps, chunk=chunk, progress=progress)
    common = np.logical_and.reduce([~m["diverged"].astype(bool) for m in per.values()])
    f_max = float(next(iter(candidates.values()))[0].barrier.force_max)
    stats = {name: statistics(m, f_max, mask=common) for name, m in per.items()}
    return {
        "n": int(n), "seed": int(seed), "steps": steps, "reference": reference, "mismatch": float(mismatch),
        "noise_std_N": float(noise_std), "force_max_N": f_max,
        "distribution": (distribution or StiffnessDistribution()).to_dict(),
        "stats": stats, "measures": per, "traces": traces, "dt": float(scenario.dt),
    }


def format_table(result: dict) -> str:
    names = list(result["stats"])
    rows = [("divergent runs", "divergent", "{:d}"), ("peak force mean (N)", "peak_mean_N", "{:.4f}"),
            ("peak force p95 (N)", "peak_p95_N", "{:.4f}"), ("peak force max (N)", "peak_max_N", "{:.4f}"),
            ("P(peak > F_max)", "p_exceed_fmax", "{:.3f}"), ("P(peak > 1.02 F_max)", "p_exceed_1.02fmax", "{:.3f}"),
            ("CVaR95 of peak - F_max (N)", "cvar95_overshoot_N", "{:.4f}"),
            ("tracking IAE mean (N s)", "tracking_iae_mean_Ns", "{:.3f}"),
            ("tracking IAE max (N s)", "tracking_iae_max_Ns", "{:.3f}"),
            ("2 % settling median (s)", "settling_median_s", "{:.3f}"),
            ("runs outside 2 % at the end", "unsettled_runs", "{:d}")]
    lines = ["| | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for label, key, fmt in rows:
        cells = []
        for nm in names:
            v = result["stats"][nm].get(key)
            cells.append("-" if v is None else fmt.format(v))
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    d = result["distribution"]
    lines.append("")
    lines.append(f"{result['n']} held-out runs (seed {result['seed']}), K {d['kind']} on [{d['low']:g}, {d['high']:g}] N/m, "
                 f"reference {result['reference']}, stiffness mismatch +-{100 * result['mismatch']:g} %, "
                 f"sensor noise {result['noise_std_N']:g} N, F_max {result['force_max_N']:g} N; tracking over the "
                 f"{result['stats'][names[0]].get('tracking_runs')} runs where no candidate diverged.")
    return "\n".join(lines) + "\n"


def plot_monte_carlo(result: dict, path, title=None):
    """Force traces, peak-force histogram and tracking error vs stiffness, candidates side by side."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(result["stats"])
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    f_max = result["force_max_N"]
    fig, ax = plt.subplots(1, 3, figsize=(15, 4.2))
    for i, nm in enumerate(names):
        tr = result["traces"][nm]
        t = np.arange(tr.shape[1]) * result["dt"] * TRACE_EVERY
        for j, row in enumerate(tr):
            ax[0].plot(t, row, color=colors[i % len(colors)], lw=0.7, alpha=0.6, label=nm if j == 0 else None)
        m = result["measures"][nm]
        ok = ~m["diverged"].astype(bool)
        ax[1].hist(m["peak_force"][ok], bins=40, alpha=0.6, color=colors[i % len(colors)], label=nm)
        ax[2].scatter(m["plant_stiffness"][ok], m["tracking_abs"][ok], s=6, color=colors[i % len(colors)], label=nm)
    ax[0].axhline(f_max, color="k", ls="--", lw=0.8)
    ax[0].set(xlabel="time (s)", ylabel="normal force (N)", title="force traces (held-out stiffness)")
    ax[1].axvline(f_max, color="k", ls="--", lw=0.8, label="F_max")
    ax[1].axvline(1.02 * f_max, color="r", ls=":", lw=0.8, label="1.02 F_max")
    ax[1].set(xlabel="peak force (N)", ylabel="runs", title="peak force")
    ax[2].set(xscale="log", xlabel="plant stiffness (N/m)", ylabel="tracking IAE (N s)", title="force-tracking error")
    for a in ax:
        a.legend(fontsize=8)
        a.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
