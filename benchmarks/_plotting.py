"""Shared figure helpers of the benchmark scripts."""

from __future__ import annotations


def label_ticks(ax, values):
    """Plain tick labels at the measured values on a log x axis (no 3×10¹ clutter)."""
    from matplotlib.ticker import NullFormatter

    ax.set_xticks(list(values))
    ax.set_xticklabels([f"{v:g}" for v in values])
    ax.xaxis.set_minor_formatter(NullFormatter())
