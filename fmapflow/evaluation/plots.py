"""Headless plots of evaluation curves (matplotlib Agg canvas, PNG files)."""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

__all__ = ["plot_kim_curves"]


def plot_kim_curves(
    curves: Mapping[str, tuple[np.ndarray, np.ndarray]],
    path: str | os.PathLike,
    *,
    title: str = "Correspondence accuracy (Kim et al. 2011 protocol)",
    xlabel: str = "geodesic error / sqrt(area)",
    ylabel: str = "% correspondences",
    dpi: int = 120,
) -> Path:
    """Plot cumulative error curves, one line per method, to a PNG file.

    Works for the Kim et al. 2011 curves (:func:`fmapflow.evaluation.metrics.kim_curve`)
    and for the segment alignment-error curves of section 4.1 (pass another ``xlabel``).
    Uses a bare Agg canvas, so it never touches pyplot's global state or needs a display.

    Parameters
    ----------
    curves : mapping of str to (thresholds, fractions)
        Label -> two equal-length 1-D arrays; fractions in [0, 1] (drawn as percent).
    path : str or Path
        Output PNG file (parent folders are created).
    title, xlabel, ylabel : str
    dpi : int

    Returns
    -------
    Path
        The written file.
    """
    if not curves:
        raise ValueError("no curves to plot")
    fig = Figure(figsize=(5.5, 4.2))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    for label, (t, f) in curves.items():
        t = np.asarray(t, dtype=float)
        f = np.asarray(f, dtype=float)
        if t.ndim != 1 or t.shape != f.shape:
            raise ValueError(f"curve {label!r}: thresholds {t.shape} and fractions {f.shape}")
        ax.plot(t, 100.0 * f, marker=".", label=str(label))
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.set_ylim(0, 100)
    ax.set_xlim(left=0)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="lower right")
    fig.tight_layout()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, format="png", dpi=dpi)
    return out
