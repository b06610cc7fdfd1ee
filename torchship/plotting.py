"""Figures: the mission map and the trainer's figures (paper Figs. "result1" .. "result5").

- :func:`plot_mission`: the mission map (current, obstacles, start, target, paths);
- :func:`plot_learning_mission` (Fig. result1): a mission's path over its current map with the
  nominal (green) and failure (red) predictions along the way, dashed where learning stopped;
- :func:`plot_paths` (Fig. result2): several missions' paths with the obstacles;
- :func:`plot_velocities` (Fig. result3): u, v, r and the sideslip angle beta = atan2(v, u);
- :func:`plot_thrusts` (Fig. result4): f1, f2, f3 with their bounds;
- :func:`plot_theta_h` (Fig. result4.5): the tightening theta^h over learning;
- :func:`plot_performance` (Fig. result5): closed-loop performance J per mission (bars).

They take plain arrays (no trainer types), so ``torchship`` never imports ``trainers``.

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
    "plot_learning_mission",
    "plot_paths",
    "plot_velocities",
    "plot_thrusts",
    "plot_theta_h",
    "plot_performance",
    "mission_colors",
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


# ---------------------------------------------------------------------- trainer figures
# the paper's Fig. result4.5 colours for missions 1, 3, 5, 7, then matplotlib's cycle
_MISSION_COLORS = ("tab:red", "tab:green", "tab:blue", "m", "tab:orange", "tab:brown", "tab:olive", "tab:cyan")
_NOMINAL_COLOR, _FAILURE_COLOR = "tab:green", "tab:red"


def mission_colors(n: int) -> list[str]:
    """n distinguishable colours, the paper's red, green, blue, magenta first."""
    return [_MISSION_COLORS[i % len(_MISSION_COLORS)] for i in range(n)]


def _np(a: ArrayLike) -> np.ndarray:
    return a.detach().cpu().numpy() if isinstance(a, Tensor) else np.asarray(a, dtype=float)


def _finish(fig: Figure, path: str | Path | None) -> Figure:
    if path is not None:
        save_figure(fig, path)
    return fig


def plot_learning_mission(
    mission: Mission,
    states: ArrayLike,
    predictions: ArrayLike | None = None,
    stop_step: int | None = None,
    stop_prediction: ArrayLike | None = None,
    every: int = 8,
    path: str | Path | None = None,
    title: str | None = None,
) -> Figure:
    """Fig. result1: the ship's path (black) over the mission's current map, with the MPC's
    predictions every ``every`` steps while learning -- nominal scenario k = 1 green, failure
    scenarios red -- and the prediction where learning stopped dashed.

    Args:
        states: the closed-loop states [T+1, >=2].
        predictions: per step, every scenario's predicted positions [T, M, N+1, 2] (or None).
        stop_step: the step where learning stopped (None: it never did).
        stop_prediction: the prediction at that step [M, N+1, 2].
    """
    states = _np(states)
    fig, ax = new_figure(7.0, 7.0)
    plot_mission(mission, trajectories={"ship path": states}, ax=ax,
                 title=title if title is not None else f"mission 1 (seed {mission.seed}): path and RMPC predictions")
    last = stop_step if stop_step is not None else len(states) - 1
    if predictions is not None:
        pred = _np(predictions)
        for k in range(0, min(last, len(pred)), max(1, every)):
            for j in range(pred.shape[1] - 1, -1, -1):
                east, north = to_plot_coords(pred[k, j])
                ax.plot(east, north, color=_NOMINAL_COLOR if j == 0 else _FAILURE_COLOR, linewidth=0.8,
                        alpha=0.7, zorder=4)
        ax.plot([], [], color=_NOMINAL_COLOR, linewidth=0.8, label="nominal prediction (k = 1)")
        ax.plot([], [], color=_FAILURE_COLOR, linewidth=0.8, label="failure predictions (k = 2, 3)")
    if stop_prediction is not None and stop_step is not None:
        sp = _np(stop_prediction)
        for j in range(sp.shape[0] - 1, -1, -1):
            east, north = to_plot_coords(sp[j])
            ax.plot(east, north, color=_NOMINAL_COLOR if j == 0 else _FAILURE_COLOR, linestyle="--",
                    linewidth=1.8, zorder=6, label="prediction where learning stopped" if j == 0 else None)
        east, north = to_plot_coords(states[stop_step])
        ax.plot([east], [north], marker="D", color="black", markersize=5, zorder=7, linestyle="none",
                label=f"learning stops (t = {stop_step * mission.dt:g} s)")
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.09), ncol=2, fontsize=8, frameon=False)
    return _finish(fig, path)


def plot_paths(mission: Mission, paths: Mapping[str, ArrayLike], path: str | Path | None = None,
               title: str = "ship paths over the missions") -> Figure:
    """Fig. result2: the closed-loop paths of several missions ({label: states [T+1, >=2]})
    with the obstacles, start and target (the current differs per mission and is not drawn)."""
    fig, ax = new_figure(6.4, 7.0)
    named = {k: _np(v) for k, v in paths.items()}
    extent = _extent(mission, named)
    draw_obstacles(ax, mission)
    draw_start_target(ax, mission)
    for (label, states), color in zip(named.items(), mission_colors(len(named))):
        east, north = to_plot_coords(states)
        ax.plot(east, north, color=color, linewidth=1.5, zorder=5, label=label)
    ax.set_xlim(extent[0], extent[1])
    ax.set_ylim(extent[2], extent[3])
    ax.set_aspect("equal")
    ax.set_xlabel("East y [m]")
    ax.set_ylabel("North x [m]")
    ax.set_title(title)
    ax.grid(True, linewidth=0.3, alpha=0.5)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.09), ncol=3, fontsize=8, frameon=False)
    return _finish(fig, path)


def plot_velocities(series: Mapping[str, ArrayLike], dt: float, path: str | Path | None = None) -> Figure:
    """Fig. result3: surge u, sway v, yaw rate r and the sideslip angle beta = atan2(v, u)
    against time, one line per entry of ``series`` ({label: states [T+1, 6]})."""
    fig, axes = new_figure(7.0, 8.0, nrows=4)
    names = (("surge u [m/s]", 3), ("sway v [m/s]", 4), ("yaw rate r [rad/s]", 5))
    for (label, states), color in zip(series.items(), mission_colors(len(series))):
        s = _np(states)
        t = np.arange(len(s)) * dt
        for ax, (_, col) in zip(axes[:3], names):
            ax.plot(t, s[:, col], color=color, linewidth=1.2, label=label)
        axes[3].plot(t, np.degrees(np.arctan2(s[:, 4], s[:, 3])), color=color, linewidth=1.2, label=label)
    for ax, (ylabel, _) in zip(axes[:3], names):
        ax.set_ylabel(ylabel)
    axes[3].set_ylabel("sideslip beta [deg]")
    axes[3].set_xlabel("time [s]")
    for ax in axes:
        ax.grid(True, linewidth=0.3, alpha=0.5)
    axes[0].set_title("velocities and sideslip angle beta = atan2(v, u)")
    axes[0].legend(loc="best", fontsize=8, ncol=min(4, max(1, len(series))))
    return _finish(fig, path)


def plot_thrusts(series: Mapping[str, ArrayLike], dt: float, a_min: ArrayLike, a_max: ArrayLike,
                 path: str | Path | None = None) -> Figure:
    """Fig. result4: the applied thrusts f1 (tunnel), f2, f3 (mains) against time with their
    bounds (dashed), one line per entry of ``series`` ({label: actions [T, 3]})."""
    lo, hi = _np(a_min), _np(a_max)
    fig, axes = new_figure(7.0, 7.0, nrows=3)
    names = ("f1 (tunnel) [N]", "f2 (main) [N]", "f3 (main) [N]")
    for (label, actions), color in zip(series.items(), mission_colors(len(series))):
        a = _np(actions)
        t = np.arange(len(a)) * dt
        for i, ax in enumerate(axes):
            ax.step(t, a[:, i], where="post", color=color, linewidth=1.0, label=label)
    for i, ax in enumerate(axes):
        ax.axhline(lo[i], color="0.3", linestyle="--", linewidth=1.0, label="bounds" if i == 0 else None)
        ax.axhline(hi[i], color="0.3", linestyle="--", linewidth=1.0)
        ax.set_ylabel(names[i])
        ax.grid(True, linewidth=0.3, alpha=0.5)
        pad = 0.05 * (hi[i] - lo[i])
        ax.set_ylim(lo[i] - pad, hi[i] + pad)
    axes[-1].set_xlabel("time [s]")
    axes[0].set_title("thruster forces")
    axes[0].legend(loc="best", fontsize=8, ncol=min(5, len(series) + 1))
    return _finish(fig, path)


def plot_theta_h(series: Mapping[str, ArrayLike], dt: float, path: str | Path | None = None,
                 scenario_names: Sequence[str] = ("nominal", "f2 failed", "f3 failed")) -> Figure:
    """Fig. result4.5: the tightening theta^h_{k,j} against time within each mission, one panel
    per (scenario k, obstacle j), one line per entry of ``series`` ({label: theta_h [T, M, N_o]})."""
    first = _np(next(iter(series.values())))
    M, No = first.shape[1], first.shape[2]
    fig, axes = new_figure(3.4 * No, 2.2 * M + 0.6, nrows=M, ncols=No)
    axes = np.asarray(axes).reshape(M, No)
    for (label, th), color in zip(series.items(), mission_colors(len(series))):
        th = _np(th)
        t = np.arange(len(th)) * dt
        for k in range(M):
            for j in range(No):
                axes[k, j].plot(t, th[:, k, j], color=color, linewidth=1.2, label=label)
    for k in range(M):
        for j in range(No):
            ax = axes[k, j]
            name = scenario_names[k] if k < len(scenario_names) else f"scenario {k + 1}"
            ax.set_title(f"theta^h, {name}, obstacle {j + 1}", fontsize=9)
            ax.set_ylabel("theta^h [-]")
            ax.grid(True, linewidth=0.3, alpha=0.5)
            ax.ticklabel_format(axis="y", useOffset=False)
            lo, hi = ax.get_ylim()
            if hi - lo < 0.02:  # an entry that barely moved: show it flat, not its rounding noise
                mid = 0.5 * (lo + hi)
                ax.set_ylim(mid - 0.01, mid + 0.01)
        axes[M - 1, 0].set_xlabel("time in mission [s]")
        axes[M - 1, No - 1].set_xlabel("time in mission [s]")
    axes[0, 0].legend(loc="best", fontsize=8)
    return _finish(fig, path)


def plot_performance(costs: Sequence[float], path: str | Path | None = None,
                     evaluation: Mapping[str, Sequence[float]] | None = None) -> Figure:
    """Fig. result5: closed-loop performance J = sum_k L(s_k, a_k) per training mission (bars);
    with ``evaluation`` ({label: J per evaluation mission}) a second panel compares them."""
    ncols = 2 if evaluation else 1
    fig, axes = new_figure(5.0 * ncols, 4.2, ncols=ncols)
    ax = axes[0] if ncols == 2 else axes
    x = np.arange(1, len(costs) + 1)
    ax.bar(x, costs, color="tab:blue", label="training mission")
    for xi, c in zip(x, costs):
        ax.annotate(f"{c:.0f}", (xi, c), ha="center", va="bottom", fontsize=7)
    ax.set_xticks(x)
    ax.set_xlabel("mission")
    ax.set_ylabel("J = sum_k L(s_k, a_k) [W step]")
    ax.set_title("closed-loop performance per training mission")
    if evaluation:
        ax2 = axes[1]
        names = list(evaluation)
        n = max(len(v) for v in evaluation.values())
        width = 0.8 / len(names)
        for i, (name, color) in enumerate(zip(names, ("0.5", "tab:green", "tab:orange", "tab:purple"))):
            vals = list(evaluation[name])
            ax2.bar(np.arange(1, len(vals) + 1) + (i - (len(names) - 1) / 2) * width, vals, width=width,
                    color=color, label=f"{name} (mean {np.mean(vals):.0f})")
        ax2.set_xticks(np.arange(1, n + 1))
        ax2.set_xlabel("evaluation mission (learning off)")
        ax2.set_ylabel("J = sum_k L(s_k, a_k) [W step]")
        ax2.set_title("initial vs learned theta")
        ax2.legend(loc="upper center", bbox_to_anchor=(0.5, -0.15), ncol=len(names), fontsize=8, frameon=False)
    return _finish(fig, path)
