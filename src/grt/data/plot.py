"""Bird's-eye-view plots of clouds, coloured by class."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .._io import atomic_path
from .labels import CLASS_NAMES, IGNORE_INDEX

__all__ = ["plot_cloud", "CLASS_COLORS"]

#: colour per class index (same order as CLASS_NAMES); ignored points grey
CLASS_COLORS = ("#1f77ff", "#ff2d2d", "#ff9f1a", "#19c819", "#b026ff", "#9a9a9a")


def _panel(ax, pts, lab, title, velocity=None):
    lab = np.asarray(lab).astype(np.int64)
    static = lab == CLASS_NAMES.index("static")
    ax.scatter(pts[static, 0], pts[static, 1], s=3, c=CLASS_COLORS[-1], alpha=0.55, linewidths=0,
               label=f"static ({int(static.sum())})")
    ign = lab == IGNORE_INDEX
    if ign.any():
        ax.scatter(pts[ign, 0], pts[ign, 1], s=10, c="k", marker="x", linewidths=0.8,
                   label=f"ignored ({int(ign.sum())})")
    for c, name in enumerate(CLASS_NAMES[:-1]):
        m = lab == c
        if m.any():
            ax.scatter(pts[m, 0], pts[m, 1], s=14, c=CLASS_COLORS[c], linewidths=0,
                       label=f"{name} ({int(m.sum())})")
            if velocity is not None:  # radial velocity as a short tick along the line of sight
                v = np.asarray(velocity)[m]
                r = np.maximum(np.hypot(pts[m, 0], pts[m, 1]), 1e-6)
                ax.quiver(pts[m, 0], pts[m, 1], pts[m, 0] / r * v * 0.4, pts[m, 1] / r * v * 0.4, color=CLASS_COLORS[c],
                          angles="xy", scale_units="xy", scale=1.0, width=0.002, alpha=0.7)
    # the ego car (rear axle at the origin) and the four sensor fields of view
    ax.add_patch(__import__("matplotlib.patches", fromlist=["Rectangle"]).Rectangle(
        (-1.0, -0.95), 4.9, 1.9, fill=True, color="k", alpha=0.8))
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, forward)")
    ax.set_ylabel("y (m, left)")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize=7, markerscale=1.5)
    if title:
        ax.set_title(title, fontsize=9)


def plot_cloud(points, labels, path, pred=None, title=None, *, velocity=None, extent=None) -> Path:
    """Write a bird's-eye view of one cloud to ``path`` (PNG), coloured by class.

    Args:
        points: (n, 2) x/y in the car frame (x forward, y left), metres.
        labels: (n,) class indices into ``CLASS_NAMES`` (``IGNORE_INDEX`` shown as x).
        pred: optional (n,) predicted classes, drawn in a second panel beside the
            ground truth.
        title: figure title.
        velocity: optional (n,) compensated radial velocity: drawn as ticks along
            the line of sight for the moving classes.
        extent: optional half-size of the view in metres (default: fit the data,
            at most 100 m).
    Returns the path written.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] < 2:
        raise ValueError(f"points must be (n, 2), got shape {pts.shape}")
    lab = np.asarray(labels)
    if lab.shape != (len(pts),):
        raise ValueError(f"labels must be ({len(pts)},), got shape {lab.shape}")
    if pred is not None and np.shape(pred) != (len(pts),):
        raise ValueError(f"pred must be ({len(pts)},), got shape {np.shape(pred)}")
    panels = [("ground truth", lab)] + ([("prediction", np.asarray(pred))] if pred is not None else [])
    # constrained layout + a tight bounding box: axis labels of equal-aspect panels are never cut off
    fig, axes = plt.subplots(1, len(panels), figsize=(7.5 * len(panels), 7.5), squeeze=False, layout="constrained")
    if extent is None:
        extent = float(np.clip(np.percentile(np.abs(pts[:, :2]), 98) if len(pts) else 50, 20, 100))
    for ax, (name, l) in zip(axes[0], panels):
        _panel(ax, pts, l, name if len(panels) > 1 else None, velocity if name == "ground truth" else None)
        ax.set_xlim(-extent, extent)
        ax.set_ylim(-extent, extent)
    if title:
        fig.suptitle(title, fontsize=10)
    path = Path(path)
    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, format="png", dpi=110, bbox_inches="tight", pad_inches=0.15)
    finally:
        plt.close(fig)
    return path
