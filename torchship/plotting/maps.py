"""The mission map's layers (current, obstacles and their tightening, start and target, paths)
and :func:`plot_mission`, the map they make together.

Each ``draw_*`` draws one layer into a given Axes, so the paper's figures (a) and (b) compose
their maps from the same layers; ``_extent``, ``_map_axes`` and ``_legend_below`` give every
map the same window, axes and legend place.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from matplotlib import colormaps
from matplotlib.axes import Axes
from matplotlib.colors import LinearSegmentedColormap
from matplotlib.figure import Figure
from matplotlib.patches import Circle
from matplotlib.patches import Ellipse as EllipsePatch
from torch import Tensor

from torchship.environment import CurrentField, Mission
from torchship.plotting._base import (
    ArrayLike,
    Trajectories,
    _finish,
    _np,
    _proxy,
    _tag,
    _theta_text,
    new_figure,
    tightened_radii,
    to_plot_coords,
)

_OBSTACLE_COLOR = "0.45"
_TIGHTENED_COLOR = "tab:purple"
_ARROW_COLOR = "#08306b"  # dark navy: current arrows read on the light speed map
# the speed map: Blues' light half, so the map stays a background for paths and arrows
_SPEED_CMAP = LinearSegmentedColormap.from_list("current_speed", colormaps["Blues"](np.linspace(0.0, 0.45, 256)))
_TRAJECTORY_COLORS = ("black", "tab:red", "tab:green", "tab:purple", "tab:orange", "tab:brown")


# ---------------------------------------------------------------------- map layers
def draw_obstacles(ax: Axes, mission: Mission) -> None:
    """Each ellipse as the solid obstacle (radii r), the constraint boundary (r + r_o, dashed;
    eq. obs) and the edge of the danger zone (h + d = 0, dotted, where L's penalty starts)."""
    grow = math.sqrt(1.0 + mission.danger_distance)  # h + d = 0 <=> |z|^2 = 1 + d
    names = ("obstacle", "obstacle + vessel radius", f"danger zone of L (d = {mission.danger_distance:g})")
    for j, obs in enumerate(mission.obstacles):
        (cx, cy), (rx, ry) = obs.center.tolist(), obs.radii.tolist()
        first = j == 0
        ix, iy = obs.inflated_radii.tolist()
        # patches take (east, north) centre, width along east (2 r_y), height along north (2 r_x)
        patches = (
            EllipsePatch((cy, cx), 2 * ry, 2 * rx, facecolor=_OBSTACLE_COLOR, edgecolor="0.2", alpha=0.8, zorder=2),
            EllipsePatch((cy, cx), 2 * iy, 2 * ix, fill=False, edgecolor="0.2", linestyle="--", zorder=2),
            EllipsePatch((cy, cx), 2 * iy * grow, 2 * ix * grow, fill=False, edgecolor="tab:red", linestyle=":",
                         linewidth=1.0, zorder=2),
        )
        for p, name in zip(patches, names):
            p.set_label(name if first else None)
            p.set_gid(name)
            ax.add_patch(p)
        ax.annotate(f"{j + 1}", (cy, cx), ha="center", va="center", color="white", fontsize=9, zorder=3)


def draw_tightened(ax: Axes, mission: Mission, theta_h: ArrayLike | float, label: str,
                   color: Any = _TIGHTENED_COLOR, linewidth: float = 1.4, legend: bool = True) -> None:
    """The tightened obstacles h + theta^h <= 0 (:func:`tightened_radii`), solid ``color``;
    ``legend=False`` tags them with ``label`` without adding a legend entry (one proxy for a
    group drawn by the caller)."""
    for j, (obs, (rx, ry)) in enumerate(zip(mission.obstacles, tightened_radii(mission, theta_h))):
        cx, cy = obs.center.tolist()
        p = EllipsePatch((cy, cx), 2 * ry, 2 * rx, fill=False, edgecolor=color, linewidth=linewidth, zorder=3,
                         label=label if (j == 0 and legend) else None)
        p.set_gid(label)
        ax.add_patch(p)


def _round_up(v: float) -> float:
    """The smallest of 1, 2, 2.5, 5 x 10^k that is >= v > 0."""
    exp = 10.0 ** math.floor(math.log10(v))
    return min(m * exp for m in (1.0, 2.0, 2.5, 5.0, 10.0) if m * exp >= v * (1 - 1e-12))


def draw_current(ax: Axes, current: CurrentField, extent: tuple[float, float, float, float],
                 n: int = 11, colorbar: bool = True) -> None:
    """The current v_c over extent = (east_min, east_max, north_min, north_max): its speed as a
    light background map (colour bar) and arrows on a square grid with n arrows across the
    narrower side, on a round scale (the legend's "1 m of arrow = ... m/s") that keeps the
    fastest within 90 % of a cell."""
    if current.n == 0:
        return
    e0, e1, n0, n1 = extent
    # the speed map, fine
    ge, gn = np.meshgrid(np.linspace(e0, e1, 120), np.linspace(n0, n1, 240))
    v = current.velocity(torch.as_tensor(np.stack((gn, ge), axis=-1), dtype=torch.float64)).numpy()
    speed = np.hypot(v[..., 0], v[..., 1])
    top = max(float(speed.max()), 1e-12)
    im = ax.imshow(speed, extent=(e0, e1, n0, n1), origin="lower", cmap=_SPEED_CMAP, vmin=0.0, vmax=top,
                   interpolation="bilinear", zorder=0, aspect="auto")
    im.set_gid("current speed [m/s]")
    # the arrows, coarse and square
    spacing = min(e1 - e0, n1 - n0) / max(n, 1)
    east, north = np.meshgrid(np.arange(e0 + spacing / 2, e1, spacing), np.arange(n0 + spacing / 2, n1, spacing))
    va = current.velocity(torch.as_tensor(np.stack((north, east), axis=-1), dtype=torch.float64)).numpy()
    scale = _round_up(top / (0.9 * spacing))  # m/s per m of arrow
    q = ax.quiver(east, north, va[..., 1], va[..., 0], color=_ARROW_COLOR, angles="xy", scale_units="xy",
                  scale=scale, width=0.005, headwidth=3.5, headlength=4, zorder=1)
    label = f"current $v_c$ (1 m of arrow = {scale:g} m/s)"
    q.set_gid(label)
    _proxy(ax, label, color=_ARROW_COLOR, marker=r"$\rightarrow$", markersize=12, linestyle="none")
    if colorbar:
        # beside the map itself: a colour bar of the layout would sit beside the map's slot,
        # which an equal-aspect map fills in height only, leaving an empty band between them
        cax = ax.inset_axes((1.04, 0.2, 0.045, 0.6))
        ax.figure.colorbar(im, cax=cax, label="current speed [m/s]")


def draw_start_target(ax: Axes, mission: Mission) -> None:
    """Start (with its heading) and the target disc."""
    x0, y0, psi0 = mission.start[:3].tolist()
    (h,) = ax.plot([y0], [x0], marker="o", color="tab:green", markersize=7, linestyle="none", zorder=4, label="start")
    h.set_gid("start")
    arrow = 2.5  # m, just long enough to read the heading
    ax.annotate("", xy=(y0 + arrow * math.sin(psi0), x0 + arrow * math.cos(psi0)), xytext=(y0, x0),
                arrowprops=dict(arrowstyle="->", color="tab:green", lw=1.5), zorder=4)
    tx, ty = mission.target.tolist()
    name = f"target (r = {mission.target_radius:g} m)"
    disc = Circle((ty, tx), mission.target_radius, facecolor="gold", edgecolor="darkgoldenrod", alpha=0.7,
                  zorder=3, label=name)
    disc.set_gid(name)
    ax.add_patch(disc)
    (star,) = ax.plot([ty], [tx], marker="*", color="darkgoldenrod", markersize=10, linestyle="none", zorder=4)
    star.set_gid(name)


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


def _draw_path(ax: Axes, states: ArrayLike, label: str, color: Any, linewidth: float = 1.6) -> None:
    east, north = to_plot_coords(states)
    (line,) = ax.plot(east, north, color=color, linewidth=linewidth, zorder=5, label=label)
    (end,) = ax.plot(east[-1:], north[-1:], marker="s", markersize=4, color=color, zorder=5)
    _tag([line, end], label)


def draw_trajectories(ax: Axes, trajectories: Trajectories) -> None:
    """One path or several: an array [T, >=2] (states or positions), a list of them, or a
    {label: array} mapping; each ends in a square."""
    for i, (label, traj) in enumerate(_as_named(trajectories)):
        _draw_path(ax, traj, label, _TRAJECTORY_COLORS[i % len(_TRAJECTORY_COLORS)])


def _extent(mission: Mission, trajectories: Trajectories, margin: float = 4.0) -> tuple[float, float, float, float]:
    """(east_min, east_max, north_min, north_max) covering everything drawn, plus a margin."""
    pts = [mission.start[:2].numpy()[None], mission.target.numpy()[None]]
    for obs in mission.obstacles:
        c, r = obs.center.numpy(), obs.inflated_radii.numpy() * math.sqrt(2.0 + mission.danger_distance)
        pts.append(np.stack((c - r, c + r)))
    for _, traj in _as_named(trajectories):
        east, north = to_plot_coords(traj)
        pts.append(np.stack((north.ravel(), east.ravel()), axis=-1))
    allp = np.concatenate(pts)
    lo, hi = allp.min(0) - margin, allp.max(0) + margin
    return float(lo[1]), float(hi[1]), float(lo[0]), float(hi[0])


def _map_axes(ax: Axes, extent: tuple[float, float, float, float], title: str) -> None:
    ax.set_xlim(extent[0], extent[1])
    ax.set_ylim(extent[2], extent[3])
    ax.set_aspect("equal")
    ax.set_xlabel("East y [m]")
    ax.set_ylabel("North x [m]")
    ax.set_title(title)
    ax.grid(True, linewidth=0.3, alpha=0.5)


def _legend_below(ax: Axes, ncol: int = 2) -> None:
    # below the map: inside it would hide the target or a path on some missions
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.08), ncol=ncol, fontsize=8, frameon=False)


def plot_mission(
    mission: Mission,
    trajectories: Trajectories = None,
    path: str | Path | None = None,
    ax: Axes | None = None,
    title: str | None = None,
    theta_h: ArrayLike | float | None = None,
) -> Figure:
    """The mission map: the current (speed map and arrows), the obstacles (with and without the
    vessel radius, the danger zone; tightened by ``theta_h`` if given), start and heading,
    target disc, trajectories; East y horizontal, North x vertical.  Draws into ``ax`` if given
    (its figure is returned), writes the figure if ``path``."""
    if ax is None:
        fig, ax = new_figure()
    else:
        fig = ax.figure
    extent = _extent(mission, trajectories)
    draw_current(ax, mission.current, extent)
    draw_obstacles(ax, mission)
    if theta_h is not None:
        th = np.broadcast_to(_np(theta_h), (len(mission.obstacles),)) if _np(theta_h).ndim < 2 else _np(theta_h)
        draw_tightened(ax, mission, theta_h, f"tightened obstacle, $\\theta^h$ = {_theta_text(th)}")
    draw_start_target(ax, mission)
    draw_trajectories(ax, trajectories)
    _map_axes(ax, extent, title if title is not None else f"mission (seed {mission.seed})")
    _legend_below(ax)
    return _finish(fig, path)
