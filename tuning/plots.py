"""Figures of a tuning run: loss curve (gradient vs the search baseline, per
rollout spent) and held-out force traces before and after tuning."""

from __future__ import annotations

import numpy as np

from fccbf_jax.files import save_figure_atomic


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_loss(history, baseline, path, weights=None, baseline_name="random search"):
    """Loss per wall-clock second (gradient vs baseline) and the weighted-in cost terms per step."""
    plt = _plt()
    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    r = [h["time_s"] for h in history]
    loss = [h["loss"] for h in history]
    best = np.minimum.accumulate(np.where(np.isfinite(loss), loss, np.inf)) if loss else []
    ax[0].plot(r, loss, ".-", lw=0.8, label="gradient (L-BFGS/Adam): loss at step")
    ax[0].plot(r, best, "-", lw=1.5, label="gradient: best so far")
    if baseline:
        ax[0].plot([h.get("time_s", 0.0) for h in baseline["history"]], [h["best_loss"] for h in baseline["history"]],
                   "-", lw=1.5, label=f"{baseline_name}: best so far")
    ax[0].set(xlabel="wall-clock seconds (compilation excluded)", ylabel="training loss (smooth projection)",
              yscale="log", title="loss at equal wall-clock")
    terms = [k for k in ("tracking", "settling", "excess", "peak", "overshoot", "tangential", "effort")
             if history and (weights is None or getattr(weights, k) > 0) and any(h.get(k, 0) > 0 for h in history)]
    for k in terms:
        ax[1].plot([h["step"] for h in history], [h[k] for h in history], label=k)
    ax[1].set(xlabel="optimiser step", ylabel="term (unweighted, batch mean)", yscale="log",
              title="cost terms with weight > 0")
    for a in ax:
        a.grid(alpha=0.3)
        a.legend(fontsize=8)
    fig.tight_layout()
    save_figure_atomic(fig, path, dpi=120)
    plt.close(fig)


def plot_before_after(heldout, path, names=("paper", "tuned")):
    """Held-out force traces of two gain sets, coloured by plant stiffness."""
    from fccbf_jax.apps.montecarlo import TRACE_EVERY

    plt = _plt()
    names = [n for n in names if n in heldout["traces"]]
    fig, ax = plt.subplots(1, len(names), figsize=(5.5 * len(names), 4), sharey=True, squeeze=False)
    cmap = plt.get_cmap("viridis")
    f_max = heldout["force_max_N"]
    for a, nm in zip(ax[0], names):
        tr = heldout["traces"][nm]
        k = heldout["measures"][nm]["plant_stiffness"][: tr.shape[0]]
        lk = np.log(k)
        c = (lk - lk.min()) / max(np.ptp(lk), 1e-12)
        t = np.arange(tr.shape[1]) * heldout["dt"] * TRACE_EVERY
        for row, ci in zip(tr, c):
            a.plot(t, row, color=cmap(ci), lw=0.8)
        a.axhline(f_max, color="k", ls="--", lw=0.8, label="F_max")
        a.set(title=f"{nm} gains: {tr.shape[0]} held-out runs", xlabel="time (s)")
        a.grid(alpha=0.3)
    ax[0][0].set_ylabel("normal force (N)")
    sm = plt.cm.ScalarMappable(cmap=cmap, norm=plt.matplotlib.colors.LogNorm(
        vmin=heldout["distribution"]["low"], vmax=heldout["distribution"]["high"]))
    fig.colorbar(sm, ax=ax[0].tolist(), label="plant stiffness (N/m)")
    save_figure_atomic(fig, path, dpi=120, bbox_inches="tight")
    plt.close(fig)
