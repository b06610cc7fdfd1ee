"""Figures: the mission map (paper Fig. "result1": path, obstacles, current map) and helpers.

Ship-plot convention: north x is the vertical axis, east y the horizontal one, so a trajectory
is drawn as ``ax.plot(y, x)``; keep that in every figure (use :func:`to_plot_coords`).

No pyplot: figures are built with ``matplotlib.figure.Figure`` and rendered by the Agg
canvas, so nothing touches pyplot's global state or the user's backend, and figures are freed
with their last reference.  New figures (e.g. the trainer's learning curves) belong here too:
build them with :func:`new_figure`, write them with :func:`save_figure`, and reuse the
``draw_*`` functions to compose panels.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Union

import numpy as np
import torch
from matplotlib import colormaps
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import LinearSegmentedColormap
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Ellipse as EllipsePatch
from torch import Tensor

from torchship.environment import CurrentField, Mission

__all__ = [
    "new_figure",
    "save_figure",
    "to_plot_coords",
    "draw_obstacles",
    "draw_current",
    "draw_start_target",
    "draw_trajectories",
    "plot_mission",
]

ArrayLike = Union[Tensor, np.ndarray, Sequence[Sequence[float]]]
Trajectories = Union[None, ArrayLike, Sequence[ArrayLike], Mapping[str, ArrayLike]]

_OBSTACLE_COLOR = "0.45"
# Blues without its near-white end, so slow-current arrows stay visible on a white background
_CURRENT_CMAP = LinearSegmentedColormap.from_list("current", colormaps["Blues"](np.linspace(0.3, 1.0, 256)))
_TRAJECTORY_COLORS = ("black", "tab:red", "tab:green", "tab:purple", "tab:orange", "tab:brown")


# ---------------------------------------------------------------------- figure plumbing
def new_figure(width: float = 6.4, height: float = 6.4, nrows: int = 1, ncols: int = 1) -> tuple[Figure, Any]:
    """A pyplot-free figure with an Agg canvas and its axes (one Axes or an array of them)."""
    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, squeeze=True)
    return fig, axes


def save_figure(fig: Figure, path: str | Path, dpi: int = 150) -> Path:
    """Write ``fig`` (format from the suffix, e.g. .png), creating parent folders."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    return path


def to_plot_coords(points: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """(east, north) arrays from positions or states [..., >=2] = [x north, y east, ...]."""
    a = points.detach().cpu().numpy() if isinstance(points, Tensor) else np.asarray(points, dtype=float)
    if a.ndim < 1 or a.shape[-1] < 2:
        raise ValueError(f"points must have shape [..., >=2] (x north, y east first), got {a.shape}")
    return a[..., 1], a[..., 0]


# ---------------------------------------------------------------------- map layers
def draw_obstacles(ax: Axes, mission: Mission) -> None:
    """Each ellipse as the solid obstacle (radii r), the constraint boundary (r + r_o, dashed;
    eq. obs) and the edge of the danger zone (h + d = 0, dotted, where L's penalty starts)."""
    grow = math.sqrt(1.0 + mission.danger_distance)  # h + d = 0 <=> |z|^2 = 1 + d
    for j, obs in enumerate(mission.obstacles):
        (cx, cy), (rx, ry) = obs.center.tolist(), obs.radii.tolist()
        first = j == 0
        # patches take (east, north) centre, width along east (2 r_y), height along north (2 r_x)
        ax.add_patch(EllipsePatch((cy, cx), 2 * ry, 2 * rx, facecolor=_OBSTACLE_COLOR, edgecolor="0.2",
                                  alpha=0.8, zorder=2, label="obstacle" if first else None))
        ix, iy = obs.inflated_radii.tolist()
        ax.add_patch(EllipsePatch((cy, cx), 2 * iy, 2 * ix, fill=False, edgecolor="0.2", linestyle="--",
                                  zorder=2, label="obstacle + vessel radius" if first else None))
        ax.add_patch(EllipsePatch((cy, cx), 2 * iy * grow, 2 * ix * grow, fill=False, edgecolor="tab:red",
                                  linestyle=":", linewidth=1.0, zorder=2,
                                  label=f"danger zone (d = {mission.danger_distance:g})" if first else None))
        ax.annotate(f"{j + 1}", (cy, cx), ha="center", va="center", color="white", fontsize=9, zorder=3)


def draw_current(ax: Axes, current: CurrentField, extent: tuple[float, float, float, float],
                 n: int = 21, colorbar: bool = True) -> None:
    """The current v_c as a quiver on an n x n grid over extent = (east_min, east_max,
    north_min, north_max), coloured by speed."""
    if current.n == 0:
        return
    e0, e1, n0, n1 = extent
    east, north = np.meshgrid(np.linspace(e0, e1, n), np.linspace(n0, n1, n))
    p = torch.as_tensor(np.stack((north, east), axis=-1), dtype=torch.float64)
    v = current.velocity(p).numpy()
    speed = np.hypot(v[..., 0], v[..., 1])
    top = max(float(speed.max()), 1e-12)
    spacing = min(e1 - e0, n1 - n0) / max(n - 1, 1)
    # the fastest arrow spans 90 % of a grid cell, so arrows never overlap and scale is readable
    q = ax.quiver(east, north, v[..., 1], v[..., 0], speed, cmap=_CURRENT_CMAP, angles="xy", scale_units="xy",
                  scale=top / (0.9 * spacing), width=0.003, zorder=1, clim=(0.0, top))
    if colorbar:
        ax.figure.colorbar(q, ax=ax, shrink=0.7, label="current speed [m/s]")


def draw_start_target(ax: Axes, mission: Mission) -> None:
    """Start (with its heading) and the target disc."""
    x0, y0, psi0 = mission.start[:3].tolist()
    ax.plot([y0], [x0], marker="o", color="tab:green", markersize=7, linestyle="none", zorder=4, label="start")
    arrow = 2.5  # m, just long enough to read the heading
    ax.annotate("", xy=(y0 + arrow * math.sin(psi0), x0 + arrow * math.cos(psi0)), xytext=(y0, x0),
                arrowprops=dict(arrowstyle="->", color="tab:green", lw=1.5), zorder=4)
    tx, ty = mission.target.tolist()
    ax.add_patch(Circle((ty, tx), mission.target_radius, facecolor="gold", edgecolor="darkgoldenrod",
                        alpha=0.7, zorder=3, label=f"target (r = {mission.target_radius:g} m)"))
    ax.plot([ty], [tx], marker="*", color="darkgoldenrod", markersize=10, linestyle="none", zorder=4)


def _as_named(trajectories: Trajectories) -> list[tuple[str, ArrayLike]]:
    if trajectories is None:
        return []
    if isinstance(trajectories, Mapping):
        return [(str(k), v) for k, v in trajectories.items()]
    single = isinstance(trajectories, (Tensor, np.ndarray)) or (
        isinstance(trajectories, Sequence) and len(trajectories) > 0
        and isinstance(trajectories[0], Sequence) and not isinstance(trajectories[0][0], Sequence)
    )
    if single:
        return [("trajectory", trajectories)]  # type: ignore[list-item]
    items = list(trajectories)  # type: ignore[arg-type]
    return [(f"trajectory {i + 1}", t) for i, t in enumerate(items)]


def draw_trajectories(ax: Axes, trajectories: Trajectories) -> None:
    """One path or several: an array [T, >=2] (states or positions), a list of them, or a
    {label: array} mapping."""
    for i, (label, traj) in enumerate(_as_named(trajectories)):
        east, north = to_plot_coords(traj)
        color = _TRAJECTORY_COLORS[i % len(_TRAJECTORY_COLORS)]
        ax.plot(east, north, color=color, linewidth=1.6, zorder=5, label=label)
        ax.plot(east[-1:], north[-1:], marker="s", markersize=4, color=color, zorder=5)


def _extent(mission: Mission, trajectories: Trajectories, margin: float = 5.0) -> tuple[float, float, float, float]:
    """(east_min, east_max, north_min, north_max) covering everything drawn, plus a margin."""
    pts = [mission.start[:2].numpy()[None], mission.target.numpy()[None]]
    for obs in mission.obstacles:
        c, r = obs.center.numpy(), obs.inflated_radii.numpy() * math.sqrt(1 + mission.danger_distance)
        pts.append(np.stack((c - r, c + r)))
    for _, traj in _as_named(trajectories):
        east, north = to_plot_coords(traj)
        pts.append(np.stack((north.ravel(), east.ravel()), axis=-1))
    allp = np.concatenate(pts)
    lo, hi = allp.min(0) - margin, allp.max(0) + margin
    return float(lo[1]), float(hi[1]), float(lo[0]), float(hi[0])


# ---------------------------------------------------------------------- figures
def plot_mission(
    mission: Mission,
    trajectories: Trajectories = None,
    path: str | Path | None = None,
    ax: Axes | None = None,
    title: str | None = None,
) -> Figure:
    """The mission map: current quiver, obstacles (with and without the vessel radius, and the
    danger zone), start and heading, target disc, trajectories; East y horizontal, North x
    vertical.  Draws into ``ax`` if given (its figure is returned), writes a PNG if ``path``."""
    if ax is None:
        fig, ax = new_figure()
    else:
        fig = ax.figure
    extent = _extent(mission, trajectories)
    draw_current(ax, mission.current, extent)
    draw_obstacles(ax, mission)
    draw_start_target(ax, mission)
    draw_trajectories(ax, trajectories)
    ax.set_xlim(extent[0], extent[1])
    ax.set_ylim(extent[2], extent[3])
    ax.set_aspect("equal")
    ax.set_xlabel("East y [m]")
    ax.set_ylabel("North x [m]")
    ax.set_title(title if title is not None else f"mission (seed {mission.seed})")
    ax.grid(True, linewidth=0.3, alpha=0.5)
    # below the map: inside it would hide the target or a path on some missions
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.09), ncol=2, fontsize=8, frameon=False)
    if path is not None:
        save_figure(fig, path)
    return fig
