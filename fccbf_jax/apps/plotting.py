"""Figures of the paper's kind from rollouts (matplotlib, Agg backend)."""

from __future__ import annotations

import numpy as np

from ..files import save_figure_atomic

__all__ = ["plot_forces", "plot_positions", "plot_control", "plot_metric_comparison"]

_LABELS = {"impedance": "impedance", "fcscc": "FCSCC (sensor)", "fcscc_ndob": "NDOB-FCSCC"}
_STYLES = {"impedance": "C0-", "fcscc": "C3-", "fcscc_ndob": "C2--"}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _finish(fig, ax, path, plt):
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure_atomic(fig, path, dpi=120)
    plt.close(fig)


def plot_forces(trajs: dict, force_max: float, path, title: str):
    """Contact force along the contact axis (Fig. 4a / 8a)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 3.8))
    for key, tr in trajs.items():
        ax.plot(tr.time, tr.force_normal, _STYLES.get(key, "-"), label=_LABELS.get(key, key))
        if key == "fcscc_ndob":
            ax.plot(tr.time, tr.force_used_normal, "C2:", lw=1, label="NDOB estimate")
    ax.axhline(force_max, color="k", ls=":", lw=1, label=r"$F_{max}$")
    ax.set(xlabel="time (s)", ylabel="contact force (N)", title=title)
    _finish(fig, ax, path, plt)


def plot_positions(trajs: dict, surface_z: float, ref_z: float, path, title: str):
    """Compliance position z of the tool (Fig. 4b / 8b)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 3.8))
    for key, tr in trajs.items():
        ax.plot(tr.time, np.asarray(tr.pose)[:, 2], _STYLES.get(key, "-"), label=_LABELS.get(key, key))
    ax.axhline(surface_z, color="k", ls=":", lw=1, label="surface")
    ax.axhline(ref_z, color="0.5", ls="-.", lw=1, label="reference")
    ax.set(xlabel="time (s)", ylabel="tool z (m)", title=title)
    _finish(fig, ax, path, plt)


def plot_control(trajs: dict, path, title: str, axis: int = 2):
    """Filtered (gamma) and nominal (gamma_d) outputs in Cartesian space, J^-T gamma (Fig. 5 / 9)."""
    plt = _plt()
    keys = [k for k in ("fcscc", "fcscc_ndob") if k in trajs]
    fig, axes = plt.subplots(len(keys), 1, figsize=(6.4, 2.6 * len(keys)), sharex=True, squeeze=False)
    for ax, key in zip(axes[:, 0], keys):
        tr = trajs[key]
        ax.plot(tr.time, np.asarray(tr.gamma_d_cartesian)[:, axis], "C0-", lw=1, label=r"$\gamma^d$ (nominal)")
        ax.plot(tr.time, np.asarray(tr.gamma_cartesian)[:, axis], "C3-", lw=1, label=r"$\gamma$ (filtered)")
        ax.set(ylabel="z force (N)", title=f"{_LABELS[key]}")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    axes[-1, 0].set_xlabel("time (s)")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    save_figure_atomic(fig, path, dpi=120)
    plt.close(fig)


def plot_metric_comparison(trajs: dict, force_max: float, path, title: str):
    """Force and tangential drift of the two projection metrics."""
    plt = _plt()
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(9.6, 3.6))
    from ..sim.rollout import NONFINITE

    for key, tr in trajs.items():
        p = np.asarray(tr.pose)
        failed = (np.asarray(tr.status) & NONFINITE) > 0
        f = np.where(failed, np.nan, np.asarray(tr.force_normal, dtype=float))
        drift = np.where(failed, np.nan, np.linalg.norm(p[:, :2] - p[0, :2], axis=1))
        label = key + (f" (diverged at {tr.time[np.argmax(failed)]:.3f} s)" if failed.any() else "")
        a1.plot(tr.time, f, label=label)
        a2.plot(tr.time, drift, label=label)
    a1.axhline(force_max, color="k", ls=":", lw=1)
    a1.set(xlabel="time (s)", ylabel="contact force (N)")
    a2.set(xlabel="time (s)", ylabel="tangential drift |xy - xy0| (m)")
    for a in (a1, a2):
        a.grid(alpha=0.3)
        a.legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    save_figure_atomic(fig, path, dpi=120)
    plt.close(fig)
