"""Figures like the paper's: collision set, RBPOAs of every step, and sampled RBPUA points."""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from rebar_env.files import atomic_write
from rebar_env.geometry import Polygon

__all__ = ["plot_pair", "save_figure"]


def plot_pair(
    ax,
    collision: Polygon,
    polygons: Sequence[Polygon | None],
    samples: Sequence[NDArray[np.float64]] = (),
    *,
    title: str | None = None,
    empty: Sequence[bool] = (),
) -> None:
    """Draw one pair on a matplotlib axis.

    :param ax: the axis.
    :param collision: the collision set (red).
    :param polygons: the RBPOA of each step (``None``: empty or unbounded; skipped).
    :param samples: per step, sampled relative positions of the true backprojection set (RBPUA).
    :param title: axis title.
    :param empty: per step, whether the set is empty (noted in the legend).
    """
    import matplotlib.pyplot as plt

    colors = plt.cm.Blues(np.linspace(0.45, 0.9, max(1, len(polygons))))
    for k, poly in enumerate(polygons):
        if poly is None:
            label = "empty" if (k < len(empty) and empty[k]) else "unbounded"
            ax.plot([], [], " ", label=f"RBPOA step {k + 1}: {label}")
            continue
        v = np.vstack([poly.vertices, poly.vertices[:1]])
        ax.fill(v[:, 0], v[:, 1], color=colors[k], alpha=0.25)
        ax.plot(v[:, 0], v[:, 1], color=colors[k], lw=1.5, label=f"RBPOA step {k + 1}")
    for k, pts in enumerate(samples):
        if len(pts):
            show = pts[:: max(1, len(pts) // 20000)]
            ax.scatter(show[:, 0], show[:, 1], s=1, color="0.35", alpha=0.4,
                       label="RBPUA samples" if k == 0 else None)  # fmt: skip
    v = np.vstack([collision.vertices, collision.vertices[:1]])
    ax.fill(v[:, 0], v[:, 1], color="tab:red", alpha=0.35)
    ax.plot(v[:, 0], v[:, 1], color="tab:red", lw=1.5, label="collision set")
    ax.set_aspect("equal")
    ax.set_xlabel(r"$p_j - p_i$ (x)")
    ax.set_ylabel(r"$p_j - p_i$ (y)")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right", fontsize=7)
    if title:
        ax.set_title(title, fontsize=9)


def save_figure(fig, path: str | os.PathLike) -> None:
    """Save a figure atomically (temp file, then rename); PNG unless the path says otherwise."""
    suffix = os.path.splitext(os.fspath(path))[1] or ".png"
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=130, bbox_inches="tight"), suffix=suffix)
