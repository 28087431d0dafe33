"""Top-down trajectory plots (paper Figs. 4 and 6): walls, furniture, the target, the path coloured by altitude."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from sim.scene import SceneSpec  # noqa: E402

from .files import save_figure  # noqa: E402


@dataclass
class Track:
    spec: SceneSpec
    poses: np.ndarray
    """(T, 4): x, y, z (m), yaw (rad) per step."""
    title: str
    target: str = ""


def plot_tracks(tracks: list[Track], path: Path, cols: int = 4, suptitle: str = "", drawn_from: dict[str, str] | None = None) -> Path:
    n = len(tracks)
    cols = max(1, min(cols, n))
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 4 * rows), squeeze=False)
    sc = None
    for ax, tr in zip(axes.ravel(), tracks, strict=False):
        sc = _draw(ax, tr)
    for ax in axes.ravel()[n:]:
        ax.axis("off")
    if sc is not None:
        fig.colorbar(sc, ax=axes.ravel().tolist(), shrink=0.6, label="altitude (m)")
    if suptitle:
        fig.suptitle(suptitle, fontsize=11)
    return save_figure(fig, path, dpi=80, drawn_from=drawn_from)


def draw_plan(ax, spec: SceneSpec, target: str) -> None:  # noqa: ANN001
    """The house from above in world x, y: walls black, furniture grey, the target's instances red."""
    for s in spec.structure:
        if s.kind == "wall":
            (cx, cy, _), (hx, hy, _) = s.center_m, s.half_m
            ax.add_patch(plt.Rectangle((cx - hx, cy - hy), 2 * hx, 2 * hy, color="0.15"))
    for o in spec.objects:
        lo, hi = o.aabb()
        is_target = o.class_name == target
        ax.add_patch(plt.Rectangle((float(lo[0]), float(lo[1])), float(hi[0] - lo[0]), float(hi[1] - lo[1]), color="crimson" if is_target else "0.65", alpha=0.9 if is_target else 0.45, lw=0))
    x0, y0, x1, y1 = spec.bounds_xy
    ax.set_xlim(x0 - 0.3, x1 + 0.3)
    ax.set_ylim(y0 - 0.3, y1 + 0.3)
    ax.set_aspect("equal")


def _draw(ax, tr: Track):  # noqa: ANN001, ANN202
    draw_plan(ax, tr.spec, tr.target)
    p = tr.poses
    ax.plot(p[:, 0], p[:, 1], "-", color="tab:blue", lw=0.8, alpha=0.6)
    sc = ax.scatter(p[:, 0], p[:, 1], c=p[:, 2], cmap="viridis", s=6, vmin=0.2, vmax=2.4, zorder=3)
    ax.plot(p[0, 0], p[0, 1], "o", color="lime", mec="k", ms=7, zorder=4)
    ax.plot(p[-1, 0], p[-1, 1], "X", color="orange", mec="k", ms=8, zorder=4)
    ax.set_title(tr.title, fontsize=8)
    ax.tick_params(labelsize=6)
    return sc
