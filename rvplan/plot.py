"""Figures (the only module of rvplan that imports matplotlib)."""

from __future__ import annotations

import numpy as np


def _plt():
    import matplotlib.pyplot as plt

    return plt


# -- convergence --------------------------------------------------------------------------

_LABELS = {
    "el_max": "EL residual (max, relative)",
    "path_change": "path change to next N",
    "energy_change": "|ΔJ_h| to next N",
    "tangential_acceleration": "‖P_TS D_tẋ(T)‖",
    "tangential_jerk": "‖P_TS(κẋ − D_t²ẋ) + A ẋ‖ at T",
    "end_acceleration": "‖D_tẋ(T)‖",
    "start_velocity": "‖ẋ(0) − v₀‖",
    "end_velocity": "‖ẋ(T) − v_N‖",
}


def plot_convergence(study, ax=None, keys=None):
    """Log-log plot of a ``ConvergenceStudy``: each quantity against h, with its fitted order
    and an h² reference line."""
    plt = _plt()
    if ax is None:
        _, ax = plt.subplots(figsize=(6.4, 4.6), constrained_layout=True)
    rows = study.rows
    h = np.array([r["h"] for r in rows])
    if keys is None:
        keys = [k for k in _LABELS if k in rows[0]]
    markers = "osD^v<>p"
    top = 0.0
    for i, k in enumerate(keys):
        v = np.array([np.nan if r.get(k) is None else r[k] for r in rows], float)
        ok = np.isfinite(v) & (v > 1e-13)
        if ok.sum() < 1:
            continue
        o = study.orders.get(k)
        label = _LABELS.get(k, k) + ("" if o is None else f"  (order {o:.2f})")
        ax.loglog(h[ok], v[ok], marker=markers[i % len(markers)], lw=1.5, ms=5, label=label)
        top = max(top, float(np.max(v[ok] * (h[0] / h[ok]) ** 2)))
    ref = 2.0 * top * (h / h[0]) ** 2  # above every curve, so that it hides none
    ax.loglog(h, ref, "k--", lw=1, alpha=0.6, label="O(h²)")
    ax.set_xlabel("time step h")
    ax.set_ylabel("residual / change")
    ax.set_title("Convergence of the discrete solutions")
    ax.grid(True, which="both", alpha=0.25)
    ax.legend(fontsize=8, loc="best")
    return ax.figure


__all__ = ["plot_convergence"]
