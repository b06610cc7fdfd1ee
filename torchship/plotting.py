r"""Figures: the mission map and the paper's figures of a learning run (Figs. "result1" .. "result5").

- :func:`plot_mission`: the mission map (current, obstacles, start, target, paths);
- :func:`plot_learning_mission` (a, Fig. result1): a mission's path over its current map, the
  nominal (green) and failure (red) predictions while learning, the prediction where learning
  stopped (dashed) and the tightened obstacles the MPC keeps out of;
- :func:`plot_paths` (b, Fig. result2): several missions' paths and their tightened obstacles,
  coloured from early (light) to late (dark);
- :func:`plot_velocities` (c, Fig. result3): u, v, r and the sideslip angle beta = atan2(v, u),
  masked where the ship is nearly at rest;
- :func:`plot_thrusts` (d, Fig. result4): f1, f2, f3 with their bounds, one mission per column;
- :func:`plot_theta_h` (e, Fig. result4.5): the tightening theta^h over the whole learning run;
- :func:`plot_performance` (f, Fig. result5): closed-loop cost J per training mission, and the
  paired comparison of the initial and the learned theta on the evaluation missions;
- :func:`plot_experiment`: all six from a run's records.

The tightening: the MPC's obstacle constraint is h(p) + theta^h <= 0 with
h = 1 - |z|^2, z the position in the inflated ellipse's axes (radii r + r_o), so the tightened
obstacle is the inflated ellipse scaled by sqrt(1 + theta^h) (:func:`tightened_radii`).

The figures take plain arrays (no trainer types), so ``torchship`` never imports ``trainers``.
Ship-plot convention: north x is the vertical axis, east y the horizontal one, so a trajectory
is drawn as ``ax.plot(y, x)`` (:func:`to_plot_coords`).  Every data artist carries a ``gid``
equal to the legend (or colour-bar) entry that explains it, so a test can check that nothing
drawn goes unexplained.

No pyplot: figures are built with ``matplotlib.figure.Figure`` and rendered by the Agg
canvas, so nothing touches pyplot's global state or the user's backend, and figures are freed
with their last reference.
"""

from __future__ import annotations

import math
from collections.abc import Collection, Mapping, Sequence
from pathlib import Path
from typing import Any, Union

import numpy as np
import torch
from matplotlib import colormaps
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import LinearSegmentedColormap
from matplotlib.figure import Figure
from matplotlib.legend_handler import HandlerTuple
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Patch, Rectangle
from matplotlib.patches import Ellipse as EllipsePatch
from torch import Tensor

from torchship.environment import CurrentField, Mission
from torchship.metrics import paired_improvement
from torchship.mpc.parameters import tightened_radii as _tightened_radii
from torchship.mpc.parameters import tightening_scale

__all__ = [
    "plot_td_errors",
    "new_figure",
    "save_figure",
    "to_plot_coords",
    "tightened_radii",
    "sideslip_deg",
    "paired_improvement",
    "draw_obstacles",
    "draw_tightened",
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
    "plot_experiment",
    "mission_colors",
    "FIGURE_NAMES",
]

ArrayLike = Union[Tensor, np.ndarray, Sequence[Sequence[float]]]
Trajectories = Union[None, ArrayLike, Sequence[ArrayLike], Mapping[str, ArrayLike]]

_OBSTACLE_COLOR = "0.45"
_TIGHTENED_COLOR = "tab:purple"
_ARROW_COLOR = "#08306b"  # dark navy: current arrows read on the light speed map
# the speed map: Blues' light half, so the map stays a background for paths and arrows
_SPEED_CMAP = LinearSegmentedColormap.from_list("current_speed", colormaps["Blues"](np.linspace(0.0, 0.45, 256)))
_TRAJECTORY_COLORS = ("black", "tab:red", "tab:green", "tab:purple", "tab:orange", "tab:brown")
_NOMINAL_COLOR, _FAILURE_COLOR = "tab:green", "tab:red"
SCENARIO_NAMES = ("nominal", "f2 failed", "f3 failed")
#: the figure files :func:`plot_experiment` writes, in the paper's order (a)-(f)
FIGURE_NAMES = ("a_mission1_predictions.png", "b_paths.png", "c_velocities.png", "d_thrusts.png",
                "e_theta_h.png", "f_performance.png")


# ---------------------------------------------------------------------- figure plumbing
def new_figure(width: float = 6.4, height: float = 6.4, nrows: int = 1, ncols: int = 1, **kw: Any) -> tuple[Figure, Any]:
    """A pyplot-free figure with an Agg canvas and its axes (one Axes or an array of them);
    ``kw`` goes to ``Figure.subplots`` (e.g. ``sharey=True``)."""
    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, squeeze=True, **kw)
    return fig, axes


def save_figure(fig: Figure, path: str | Path, dpi: int = 150) -> Path:
    """Write ``fig`` (format from the suffix, e.g. .png), creating parent folders."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    return path


def _covered_width(fig: Figure) -> float:
    """Inches of the figure's width under some axes (labels included), legend or colour bar:
    the rest is empty margin."""
    fig.canvas.draw()  # the constrained layout places everything
    renderer = fig.canvas.get_renderer()
    boxes = [ax.get_tightbbox(renderer) for ax in fig.axes] + [leg.get_window_extent(renderer) for leg in fig.legends]
    spans = sorted((b.x0, b.x1) for b in boxes if b is not None and b.width > 0)
    covered, end = 0.0, -np.inf
    for x0, x1 in spans:
        x0 = max(x0, end)
        if x1 > x0:
            covered += x1 - x0
            end = x1
    return covered / fig.dpi


def _trim_width(fig: Figure, pad: float = 0.25, rounds: int = 3) -> None:
    """Narrow a figure of equal-aspect maps to what they fill.  A map's width follows from its
    height (metres are square), so a wider figure only adds empty bands beside the map and
    between it and its colour bar; each round takes the empty width off."""
    for _ in range(rounds):
        width, height = fig.get_size_inches()
        spare = width - _covered_width(fig) - pad
        if spare < 0.05:
            return
        fig.set_size_inches(width - spare, height)


def _finish(fig: Figure, path: str | Path | None) -> Figure:
    if path is not None:
        save_figure(fig, path)
    return fig


def _np(a: ArrayLike) -> np.ndarray:
    return a.detach().cpu().numpy() if isinstance(a, Tensor) else np.asarray(a, dtype=float)


def _tag(artists: Any, gid: str) -> None:
    """Name what explains these artists (their legend entry); see the module docstring."""
    for a in artists if isinstance(artists, (list, tuple)) else [artists]:
        a.set_gid(gid)


def _proxy(ax: Axes, gid: str, **line: Any) -> Line2D:
    """An empty line that only carries a legend entry (for groups drawn without labels)."""
    (h,) = ax.plot([], [], label=gid, **line)
    h.set_gid(gid)
    return h


def to_plot_coords(points: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """(east, north) arrays from positions or states [..., >=2] = [x north, y east, ...]."""
    a = _np(points)
    if a.ndim < 1 or a.shape[-1] < 2:
        raise ValueError(f"points must have shape [..., >=2] (x north, y east first), got {a.shape}")
    return a[..., 1], a[..., 0]


def mission_colors(n: int) -> list[tuple[float, float, float, float]]:
    """n colours of a sequential map (plasma), light orange for the first mission to dark
    blue-purple for the last: their lightness falls monotonically, so order reads at a glance."""
    cmap = colormaps["plasma"]
    return [cmap(0.8 * (1.0 - i / (n - 1)) if n > 1 else 0.0) for i in range(n)]


# ---------------------------------------------------------------------- small computations
def tightened_radii(mission: Mission, theta_h: ArrayLike | float) -> np.ndarray:
    """Semi-axes [N_o, 2] (north, east) of the tightened obstacles h(p) + theta^h <= 0.

    h = 1 - |z|^2 with z the position in the inflated ellipse's axes (radii r + r_o), so the
    tightened boundary is |z|^2 = 1 + theta^h: the inflated radii times sqrt(1 + theta^h).
    ``theta_h`` is a number, one per obstacle [N_o], or per scenario and obstacle [M, N_o]
    (then the nominal scenario's row 0 is used).
    """
    th = _np(theta_h)
    n_o = len(mission.obstacles)
    if th.ndim == 2:
        th = th[0]
    th = np.broadcast_to(th, (n_o,))
    inflated = np.array([o.inflated_radii.tolist() for o in mission.obstacles], dtype=float).reshape(n_o, 2)
    return _tightened_radii(inflated, th)


def sideslip_deg(states: ArrayLike, min_speed: float = 0.1) -> np.ndarray:
    """The sideslip angle beta = atan2(v, u) in degrees per state [T, >=5], NaN where the speed
    sqrt(u^2 + v^2) is below ``min_speed`` (m/s): at rest the angle of two near-zero speeds
    is noise and swings by tens of degrees."""
    s = _np(states)
    beta = np.degrees(np.arctan2(s[:, 4], s[:, 3]))
    return np.where(np.hypot(s[:, 3], s[:, 4]) < min_speed, np.nan, beta)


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


def _break_at_wraps(t: np.ndarray, angle_deg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(t, angle) with a NaN point between two samples more than 180 deg apart: an angle in
    (-180, 180] that crosses +-180 jumps by ~360 deg, which a line would draw as a vertical
    stroke across the panel; the jump is the wrap, not a motion."""
    finite = np.flatnonzero(np.isfinite(angle_deg))
    jumps = finite[1:][np.abs(np.diff(angle_deg[finite])) > 180.0]
    if not jumps.size:
        return t, angle_deg
    return np.insert(t, jumps, 0.5 * (t[jumps - 1] + t[jumps])), np.insert(angle_deg, jumps, np.nan)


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


# ---------------------------------------------------------------------- figures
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


def _theta_text(theta_h: ArrayLike) -> str:
    th = _np(theta_h)
    th = th[0] if th.ndim == 2 else th.reshape(-1)
    return " / ".join(f"{t:.3f}" for t in th)


def plot_learning_mission(
    mission: Mission,
    states: ArrayLike,
    predictions: ArrayLike | None = None,
    stop_step: int | None = None,
    stop_prediction: ArrayLike | None = None,
    every: int = 8,
    path: str | Path | None = None,
    title: str | None = None,
    theta_h: ArrayLike | None = None,
    theta_h_initial: ArrayLike | float | None = None,
) -> Figure:
    """(a), Fig. result1: the ship's path (black) over the mission's current map, the MPC's
    predictions every ``every`` steps while learning -- nominal scenario k = 1 green, failure
    scenarios red -- the prediction where learning stopped dashed, and the nominal scenario's
    tightened obstacles (purple) beside the inflated ones (dashed).

    Args:
        states: the closed-loop states [T+1, >=2].
        predictions: per step, every scenario's predicted positions [T, M, N+1, 2] (or None).
        stop_step: the step where learning stopped (None: it never did).
        stop_prediction: the prediction at that step [M, N+1, 2].
        theta_h: the tightening where learning stopped [M, N_o] (or the mission's last).
        theta_h_initial: the tightening at the start of learning (for the legend).
    """
    states = _np(states)
    fig, ax = new_figure(6.2, 8.6)
    extent = _extent(mission, {"ship path": states})
    draw_current(ax, mission.current, extent)
    draw_obstacles(ax, mission)
    if theta_h is not None:
        where = "where learning stopped" if stop_step is not None else "at the mission's end"
        label = f"tightened (nominal), $\\theta^h$ = {_theta_text(theta_h)} {where}"
        if theta_h_initial is not None:
            label += f"\n    (obstacle 1 / 2; {_theta_text(np.broadcast_to(_np(theta_h_initial), _np(theta_h).shape))} at the start)"
        draw_tightened(ax, mission, theta_h, label)
    draw_start_target(ax, mission)
    _draw_path(ax, states, "ship path", "black")
    last = stop_step if stop_step is not None else len(states) - 1
    if predictions is not None:
        pred = _np(predictions)
        names = ("nominal prediction (k = 1)", "failure predictions (k = 2, 3)")
        for k in range(0, min(last, len(pred)), max(1, every)):
            for j in range(pred.shape[1] - 1, -1, -1):
                east, north = to_plot_coords(pred[k, j])
                (line,) = ax.plot(east, north, color=_NOMINAL_COLOR if j == 0 else _FAILURE_COLOR, linewidth=0.8,
                                  alpha=0.75, zorder=4)
                line.set_gid(names[0] if j == 0 else names[1])
        _proxy(ax, names[0], color=_NOMINAL_COLOR, linewidth=0.8)
        _proxy(ax, names[1], color=_FAILURE_COLOR, linewidth=0.8)
    if stop_prediction is not None and stop_step is not None:
        sp = _np(stop_prediction)
        names = ("nominal prediction where learning stopped", "failure predictions where learning stopped")
        for j in range(sp.shape[0] - 1, -1, -1):
            east, north = to_plot_coords(sp[j])
            name = names[0] if j == 0 else names[1]
            (line,) = ax.plot(east, north, color=_NOMINAL_COLOR if j == 0 else _FAILURE_COLOR, linestyle="--",
                              linewidth=1.8, zorder=6, label=name if j <= 1 else None)
            line.set_gid(name)
        east, north = to_plot_coords(states[stop_step])
        name = f"learning stops (t = {stop_step * mission.dt:g} s)"
        (m,) = ax.plot([east], [north], marker="D", color="black", markersize=5, zorder=7, linestyle="none", label=name)
        m.set_gid(name)
    _map_axes(ax, extent, title if title is not None else f"mission 1 (seed {mission.seed}): path and RMPC predictions")
    _legend_below(ax, ncol=1 if theta_h is not None else 2)
    _trim_width(fig)
    return _finish(fig, path)


def _zoom_window(mission: Mission, named: Mapping[str, np.ndarray], theta_h: Mapping[str, ArrayLike]
                 ) -> tuple[int, tuple[float, float, float, float]]:
    """The obstacle whose nominal theta^h differs most between the missions, and a window
    (east_min, east_max, north_min, north_max) on its side the paths pass, from its danger zone
    (inflated boundary) out past its tightened boundaries."""
    th = np.array([_np(theta_h[k])[0] if _np(theta_h[k]).ndim == 2 else np.broadcast_to(_np(theta_h[k]), (len(mission.obstacles),))
                   for k in named if k in theta_h])
    j = int(np.argmax(th.max(0) - th.min(0)))
    obs = mission.obstacles[j]
    (cx, cy), (_, iy) = obs.center.tolist(), obs.inflated_radii.tolist()
    east_at = [np.interp(cx, *(lambda e, n: (n[np.argsort(n)], e[np.argsort(n)]))(*to_plot_coords(st)))
               for st in named.values()]
    side = -1.0 if float(np.mean(east_at)) < cy else 1.0
    outer = iy * float(tightening_scale(th[:, j].max()))
    e_lo, e_hi = sorted((cy + side * (iy - 0.3), cy + side * (outer + 1.5)))
    half = 1.4 * (e_hi - e_lo)
    return j, (e_lo, e_hi, cx - half, cx + half)


def plot_paths(mission: Mission, paths: Mapping[str, ArrayLike], path: str | Path | None = None,
               title: str = "ship paths over the missions", theta_h: Mapping[str, ArrayLike] | None = None,
               colors: Sequence[Any] | None = None) -> Figure:
    """(b), Fig. result2: the closed-loop paths of several missions ({label: states [T+1, >=2]})
    with the obstacles, start and target, coloured early (light) to late (dark) by
    :func:`mission_colors` (or ``colors``).  With ``theta_h`` ({label: theta^h [M, N_o]}, e.g. at
    each mission's end) each mission's tightened obstacles in its colour, and (with two missions
    or more) a second panel zooms onto the flank of the obstacle whose theta^h differs most
    between them, on the side the paths pass.
    The current differs per mission and is not drawn."""
    named = {k: _np(v) for k, v in paths.items()}
    zoom = theta_h is not None and sum(k in theta_h for k in named) >= 2  # a zoom compares missions
    extent = _extent(mission, named)
    if zoom:
        j, window = _zoom_window(mission, named, theta_h)
        # each panel as wide as its map at the common height: no empty band between them
        ratios = tuple((e1 - e0) / (n1 - n0) for e0, e1, n0, n1 in (extent, window))
        fig, (ax, axz) = new_figure(7.6, 8.0, ncols=2, width_ratios=ratios)
    else:
        fig, ax = new_figure(5.6, 8.0)
    colors = list(colors) if colors is not None else mission_colors(len(named))
    tight = "tightened obstacles: nominal $\\theta^h$ (obstacle 1 / 2)\nat each mission's end, in its colour"
    texts = {}
    for target in ([ax, axz] if zoom else [ax]):
        draw_obstacles(target, mission)
        draw_start_target(target, mission)
        for (label, states), color in zip(named.items(), colors):
            text = label
            if theta_h is not None and label in theta_h:
                draw_tightened(target, mission, theta_h[label], tight, color=color, linewidth=1.0, legend=False)
                text = f"{label}: $\\theta^h$ = {_theta_text(theta_h[label])}"
            texts[label] = text
            east, north = to_plot_coords(states)
            (line,) = target.plot(east, north, color=color, linewidth=1.6, zorder=5, label=text)
            (end,) = target.plot(east[-1:], north[-1:], marker="s", markersize=4, color=color, zorder=5)
            _tag([line, end], text)
    _map_axes(ax, extent, title)
    handles, labels = ax.get_legend_handles_labels()
    if theta_h is not None:
        handles.append(Patch(fill=False, edgecolor="0.3", linewidth=1.0))
        labels.append(tight)
    if zoom:
        name = f"zoomed: obstacle {j + 1}'s flank (right)"
        e0, e1, n0, n1 = window
        rect = Rectangle((e0, n0), e1 - e0, n1 - n0, fill=False, edgecolor="black", linewidth=0.8, zorder=6, gid=name)
        ax.add_patch(rect)
        handles.append(Patch(fill=False, edgecolor="black", linewidth=0.8))
        labels.append(name)
        _map_axes(axz, window, f"obstacle {j + 1}, zoomed")
        for t in list(axz.texts):  # obstacle numbers off-window
            t.remove()
    # the figure's, not the map's: a map's legend widens the map's slot and opens a gap
    # between the map and the zoom
    fig.legend(handles, labels, loc="outside lower center", ncol=1, fontsize=8, frameon=False)
    _trim_width(fig)
    return _finish(fig, path)


def _stop_line(ax: Axes, t: float, color: Any) -> None:
    line = ax.axvline(t, color=color, linestyle="--", linewidth=1.0, alpha=0.9)
    line.set_gid("learning stops (dashed, the mission's colour)")


def plot_velocities(series: Mapping[str, ArrayLike], dt: float, path: str | Path | None = None,
                    stop_steps: Mapping[str, int | None] | None = None, min_speed: float = 0.1,
                    colors: Sequence[Any] | None = None) -> Figure:
    """(c), Fig. result3: surge u, sway v, yaw rate r and the sideslip angle beta = atan2(v, u)
    against time, one line per entry of ``series`` ({label: states [T+1, 6]}).  beta is left
    out where the speed is below ``min_speed`` (:func:`sideslip_deg`); ``stop_steps``
    ({label: step}) marks where learning stopped (a dashed line in the mission's colour)."""
    fig, axes = new_figure(7.0, 8.6, nrows=4, sharex=True)
    colors = list(colors) if colors is not None else mission_colors(len(series))
    names = (("surge u [m/s]", 3), ("sway v [m/s]", 4), ("yaw rate r [rad/s]", 5))
    stops = "learning stops (dashed, the mission's colour)"
    any_stop = False
    for (label, states), color in zip(series.items(), colors):
        s = _np(states)
        t = np.arange(len(s)) * dt
        for ax, (_, col) in zip(axes[:3], names):
            (line,) = ax.plot(t, s[:, col], color=color, linewidth=1.2, label=label if col == 3 else None)
            line.set_gid(label)
        (line,) = axes[3].plot(*_break_at_wraps(t, sideslip_deg(s, min_speed)), color=color, linewidth=1.2)
        line.set_gid(label)
        stop = (stop_steps or {}).get(label)
        if stop is not None:
            any_stop = True
            for ax in axes:
                _stop_line(ax, stop * dt, color)
    for ax, (ylabel, _) in zip(axes[:3], names):
        ax.set_ylabel(ylabel)
    axes[3].set_ylabel("sideslip $\\beta$ [deg]")
    axes[3].set_xlabel("time in mission [s]")
    note = f"$\\beta$ not drawn where the speed is below {min_speed:g} m/s (atan2 of ~0 / ~0)"
    fast = [np.hypot(s[:, 3], s[:, 4])[np.abs(sideslip_deg(s, min_speed)) > 45.0] for s in map(_np, series.values())]
    fast = np.concatenate(fast) if fast else np.zeros(0)
    if fast.size:
        note += f";\n|$\\beta$| > 45 deg only at {fast.min():.1f}-{fast.max():.1f} m/s: the ship moves sideways, not noise"
    # above the panel, not in it: inside, some mission's curve runs under any corner
    axes[3].set_title(note, loc="left", fontsize=7, color="0.3")
    for ax in axes:
        ax.grid(True, linewidth=0.3, alpha=0.5)
    axes[0].set_title("velocities and sideslip angle $\\beta$ = atan2(v, u)")
    handles, labels = axes[0].get_legend_handles_labels()
    if any_stop:
        handles.append(Line2D([], [], color="0.3", linestyle="--", linewidth=1.0))
        labels.append(stops)
    fig.legend(handles, labels, loc="outside lower center", ncol=min(len(labels), 3), fontsize=8, frameon=False)
    return _finish(fig, path)


def plot_thrusts(series: Mapping[str, ArrayLike], dt: float, a_min: ArrayLike, a_max: ArrayLike,
                 path: str | Path | None = None, stop_steps: Mapping[str, int | None] | None = None,
                 colors: Sequence[Any] | None = None) -> Figure:
    """(d), Fig. result4: the applied thrusts f1 (tunnel), f2, f3 (mains) against time with
    their bounds (dashed), one column per entry of ``series`` ({label: actions [T, 3]}), one
    row per thruster, with where learning stopped (``stop_steps``)."""
    lo, hi = _np(a_min), _np(a_max)
    n = len(series)
    colors = list(colors) if colors is not None else mission_colors(n)
    fig, axes = new_figure(2.6 * n + 1.0, 6.6, nrows=3, ncols=n, sharex=True, sharey="row")
    axes = np.asarray(axes).reshape(3, n)
    names = ("f1 (tunnel) [N]", "f2 (main) [N]", "f3 (main) [N]")
    bounds, stops = "bounds", "learning stops"
    any_stop = False
    for c, ((label, actions), color) in enumerate(zip(series.items(), colors)):
        a = _np(actions)
        t = np.arange(len(a)) * dt
        stop = (stop_steps or {}).get(label)
        for i in range(3):
            ax = axes[i, c]
            (line,) = ax.step(t, a[:, i], where="post", color=color, linewidth=1.0)
            line.set_gid("applied thrust (the mission's colour)")
            for b in (lo[i], hi[i]):
                ax.axhline(b, color="0.3", linestyle="--", linewidth=1.0).set_gid(bounds)
            if stop is not None:
                any_stop = True
                ax.axvline(stop * dt, color="black", linestyle=":", linewidth=1.2).set_gid(stops)
            ax.grid(True, linewidth=0.3, alpha=0.5)
            pad = 0.06 * (hi[i] - lo[i])
            ax.set_ylim(lo[i] - pad, hi[i] + pad)
        axes[0, c].set_title(label, fontsize=10, color=color)
        axes[2, c].set_xlabel("time in mission [s]")
    for i in range(3):
        axes[i, 0].set_ylabel(names[i])
    handles = [Line2D([], [], color=colors[-1] if colors else "k", linewidth=1.0),
               Line2D([], [], color="0.3", linestyle="--", linewidth=1.0)]
    labels = ["applied thrust (the mission's colour)", bounds]
    if any_stop:
        handles.append(Line2D([], [], color="black", linestyle=":", linewidth=1.2))
        labels.append(stops)
    fig.suptitle("thruster forces")
    fig.legend(handles, labels, loc="outside lower center", ncol=len(labels), fontsize=8, frameon=False)
    return _finish(fig, path)


def plot_theta_h(series: Mapping[str, ArrayLike], dt: float | None = None, path: str | Path | None = None,
                 scenario_names: Sequence[str] = SCENARIO_NAMES, initial: ArrayLike | float | None = None,
                 stop_steps: Mapping[str, int | None] | None = None, colors: Sequence[Any] | None = None) -> Figure:
    """(e), Fig. result4.5: the tightening theta^h_{k,j} over the learning run, one panel per
    (scenario k, obstacle j), all on one y-scale, the missions of ``series`` ({label: theta_h
    [T, M, N_o]}, in order) one after another on a cumulative step axis, each in its colour.

    With ``stop_steps`` ({label: step}) only each mission's learning steps are drawn (theta^h
    does not change after learning stops); ``initial`` (theta^h before the first update) is
    drawn as a dotted line.  ``dt`` is unused (kept for callers of the per-mission version).
    """
    del dt
    arrays = {k: _np(v) for k, v in series.items()}
    first = next(iter(arrays.values()))
    M, No = first.shape[1], first.shape[2]
    colors = list(colors) if colors is not None else mission_colors(len(arrays))
    fig, axes = new_figure(3.6 * No + 0.4, 2.0 * M + 1.2, nrows=M, ncols=No, sharex=True, sharey=True)
    axes = np.asarray(axes).reshape(M, No)
    start = 0
    values: list[np.ndarray] = []
    prev = np.zeros((0, M, No))
    boundary = "start of a mission"
    for c, ((label, th), color) in enumerate(zip(arrays.items(), colors)):
        stop = (stop_steps or {}).get(label)
        if stop is not None:
            th = th[:stop]
        n_steps = len(th)
        x = start + np.arange(n_steps)
        values.append(th.reshape(n_steps, M * No))
        if c > 0 and len(prev):  # join the previous mission's last value: one curve over the run
            x, th = np.concatenate(([start - 1], x)), np.concatenate((prev[-1:], th))
        prev = th
        for k in range(M):
            for j in range(No):
                ax = axes[k, j]
                (line,) = ax.plot(x, th[:, k, j], color=color, linewidth=1.4,
                                  label=label if (k == 0 and j == 0) else None)
                line.set_gid(label)
                if c > 0:
                    ax.axvline(start - 0.5, color="0.75", linewidth=0.6, zorder=0).set_gid(boundary)
        start += n_steps
    all_values = np.concatenate(values) if values else np.zeros((0, 1))
    if all_values.size == 0:  # no learning step at all: centre on the start
        all_values = np.broadcast_to(_np(initial if initial is not None else 0.0), (1, M * No))
    lo, hi = float(np.nanmin(all_values)), float(np.nanmax(all_values))
    if initial is not None:
        init = np.broadcast_to(_np(initial), (M, No))
        lo, hi = min(lo, float(init.min())), max(hi, float(init.max()))
    pad = max(0.08 * (hi - lo), 0.005)
    for k in range(M):
        for j in range(No):
            ax = axes[k, j]
            if initial is not None:
                ax.axhline(init[k, j], color="0.2", linestyle=":", linewidth=1.0).set_gid("$\\theta^h$ at the start")
            name = scenario_names[k] if k < len(scenario_names) else f"scenario {k + 1}"
            ax.set_title(f"{name} (k = {k + 1}), obstacle {j + 1}", fontsize=9)
            ax.grid(True, linewidth=0.3, alpha=0.5)
            ax.ticklabel_format(axis="y", useOffset=False)
        axes[k, 0].set_ylabel("$\\theta^h$ [-]")
    axes[0, 0].set_ylim(lo - pad, hi + pad)
    what = "learning steps" if stop_steps else "steps"
    for j in range(No):
        axes[M - 1, j].set_xlabel(f"{what}, cumulative over the missions")
    handles, labels = axes[0, 0].get_legend_handles_labels()
    if initial is not None:
        handles.append(Line2D([], [], color="0.2", linestyle=":", linewidth=1.0))
        labels.append("$\\theta^h$ at the start")
    if len(arrays) > 1:
        handles.append(Line2D([], [], color="0.75", linewidth=0.6))
        labels.append(boundary)
    fig.suptitle("tightening $\\theta^h$ over the learning run (one y-scale for all panels)")
    fig.legend(handles, labels, loc="outside lower center", ncol=min(len(labels), 5), fontsize=8, frameon=False)
    return _finish(fig, path)


def plot_td_errors(deltas: Mapping[str, ArrayLike], costs: Mapping[str, ArrayLike], path: str | Path | None = None,
                   unit: str = "L") -> Figure:
    """The TD errors' distribution per training mission: a box per mission (whiskers at the 5th and
    95th percentiles, the rest as points) with each mission's median stage cost +-L as the scale
    a TD error is to be read against.  ``deltas`` and ``costs``: {mission label: the learning
    steps' TD errors}, {label: their stage costs, in the TD error's unit} (``unit`` names it)."""
    labels = list(deltas)
    if not labels or set(labels) != set(costs):
        raise ValueError("deltas and costs must name the same, at least one, missions")
    fig, ax = new_figure(max(5.0, 0.8 * len(labels) + 2.0), 4.2)
    data = [_np(deltas[k]).ravel() for k in labels]
    ax.boxplot(data, whis=(5, 95), showfliers=True, flierprops={"markersize": 2, "alpha": 0.5})
    scale = [float(np.median(_np(costs[k]))) if _np(costs[k]).size else np.nan for k in labels]
    x = np.arange(1, len(labels) + 1)
    ax.fill_between(x, -np.asarray(scale), np.asarray(scale), step="mid", color="tab:blue", alpha=0.12,
                    label=f"+- the mission's median {unit}")
    ax.axhline(0.0, color="0.4", linewidth=0.8)
    ax.set_xticks(x, labels, rotation=30 if len(labels) > 8 else 0)
    ax.set_xlabel("training mission")
    ax.set_ylabel(f"TD error [{unit} units]")
    ax.set_title("TD errors of the learning steps per mission (box: quartiles, whiskers: 5-95 %)")
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3)
    return _finish(fig, path)


def plot_performance(costs: Sequence[float], path: str | Path | None = None,
                     evaluation: Mapping[str, Sequence[float]] | None = None, dt: float | None = None,
                     n_boot: int = 10_000) -> Figure:
    """(f), Fig. result5: closed-loop cost J = sum_k L(s_k, a_k) per training mission (bars, L
    in W per step of ``dt``; with ``dt`` a second axis gives sum_k L dt in kJ).  With
    ``evaluation`` ({"initial ...": J per mission, "learned ...": J per mission}, the same
    missions) a second panel shows the paired difference 1 - J_learned / J_initial per mission
    and, on the figure, the improvement of the mean J with its bootstrap 95 % interval (the
    console's headline) and the paired median (:func:`paired_improvement`)."""
    ncols = 2 if evaluation else 1
    fig, axes = new_figure(5.4 * ncols, 4.6, ncols=ncols)
    ax = axes[0] if ncols == 2 else axes
    x = np.arange(1, len(costs) + 1)
    bars = "J of each training mission (colour: early to late, as in (b), (c), (e))"
    colors = mission_colors(len(costs))
    for xi, c, color in zip(x, costs, colors):
        _tag(list(ax.bar([xi], [c], color=color)), bars)
        ax.annotate(f"{c:.0f}", (xi, c), ha="center", va="bottom", fontsize=7)
    ax.set_xticks(x)
    ax.set_xlabel("training mission")
    ax.set_ylabel("J = \u03a3 L(s_k, a_k)   (L in W, one term per step)")
    if dt is not None:
        sec = ax.secondary_yaxis("right", functions=(lambda j: j * dt / 1e3, lambda e: e * 1e3 / dt))
        sec.set_ylabel(f"\u03a3 L dt [kJ]   (dt = {dt:g} s)")
    title = "closed-loop cost per training mission"
    if len(costs) >= 2:
        title += f"\nlast vs first: {100 * (1 - costs[-1] / costs[0]):+.1f} % (different missions)"
    ax.set_title(title, fontsize=10)
    ax.set_ylim(0, 1.12 * max(costs))
    ax.legend([tuple(Patch(color=c) for c in colors[:: max(1, len(colors) // 4)])], [bars],
              handler_map={tuple: HandlerTuple(ndivide=None, pad=0)}, loc="upper center",
              bbox_to_anchor=(0.5, -0.15), fontsize=8, frameon=False)
    if evaluation:
        ax2 = axes[1]
        names = list(evaluation)
        if len(names) != 2:
            raise ValueError(f"evaluation must map two thetas (initial, learned) to J per mission, got {names}")
        res = paired_improvement(evaluation[names[0]], evaluation[names[1]], n_boot=n_boot)
        d = 100 * res["paired"]
        xs = np.arange(1, len(d) + 1)
        better, worse = "learned theta cheaper", "learned theta dearer"
        for xi, di in zip(xs, d):
            _tag(list(ax2.bar([xi], [di], color="tab:green" if di > 0 else "tab:red", alpha=0.8)), better if di > 0 else worse)
            ax2.annotate(f"{di:+.1f}" if abs(di) >= 0.05 else "0.0", (xi, di), ha="center", va="bottom" if di >= 0 else "top", fontsize=7,
                         xytext=(0, 2 if di >= 0 else -2), textcoords="offset points")
        lo, hi = (100 * c for c in res["ci"])
        med, mean_imp = 100 * res["median"], 100 * res["improvement_mean"]
        if res["n"] >= 2:  # the console's headline and interval, to the same digits
            band = (f"improvement of the mean J {mean_imp:+.1f} %, bootstrap {100 * res['level']:.0f} % interval "
                    f"[{lo:+.1f}, {hi:+.1f}] %")
        else:  # resampling one mission says nothing
            band = f"improvement of the mean J {mean_imp:+.1f} % (1 mission: no interval)"
            lo = hi = mean_imp
        median_name = f"paired median {med:+.1f} %"
        ax2.axhspan(lo, hi, color="0.5", alpha=0.2, zorder=0).set_gid(band)
        ax2.axhline(mean_imp, color="0.2", linewidth=1.2).set_gid(band)
        ax2.axhline(med, color="0.2", linewidth=1.0, linestyle=":").set_gid(median_name)
        ax2.set_xticks(xs)
        ax2.set_xlabel("evaluation mission (learning and exploration off)")
        ax2.set_ylabel("1 - J_learned / J_initial  [%]   (> 0: learned cheaper)")
        ax2.set_title(f"learned vs initial theta on the same {res['n']} mission{'s' if res['n'] > 1 else ''}",
                      fontsize=10)
        text = (f"mean J: {res['mean_initial']:.0f} (initial) -> {res['mean_final']:.0f} (learned); "
                f"lower J is better\n{band}\n{median_name}")
        ax2.text(0.02, 0.98, text, transform=ax2.transAxes, va="top", fontsize=7.5,
                 bbox=dict(facecolor="white", edgecolor="0.7", alpha=0.9))
        span = max(abs(d).max(), abs(lo), abs(hi), 1.0)
        ax2.set_ylim(-1.35 * span, 1.9 * span)  # room for the three lines of numbers above the bars
        handles = [Patch(color="tab:green", alpha=0.8), Patch(color="tab:red", alpha=0.8),
                   (Patch(color="0.5", alpha=0.2), Line2D([], [], color="0.2", linewidth=1.2)),
                   Line2D([], [], color="0.2", linewidth=1.0, linestyle=":")]
        labels = [better, worse, band, median_name]
        ax2.legend(handles, labels, loc="upper center", bbox_to_anchor=(0.5, -0.15), ncol=1, fontsize=8,
                   frameon=False)
        ax2.grid(True, axis="y", linewidth=0.3, alpha=0.6)
    return _finish(fig, path)


# ---------------------------------------------------------------------- a whole run
def plot_experiment(
    missions: Sequence[Mapping[str, Any]],
    arrays: Sequence[Mapping[str, np.ndarray]],
    out_dir: str | Path,
    evaluation: Mapping[str, Sequence[Mapping[str, Any]]] | None = None,
    theta_h_initial: ArrayLike | float | None = None,
    a_min: ArrayLike | None = None,
    a_max: ArrayLike | None = None,
    shown: Sequence[int] = (1, 3, 5, 7),
    only: Collection[str] | None = None,
) -> list[Path]:
    """The paper's figures (a)-(f) of a learning run into ``out_dir`` (:data:`FIGURE_NAMES`);
    returns the paths drawn.

    Args:
        missions: per training mission, in order: a mapping with ``mission`` (the
            :meth:`Mission.to_dict`), ``cost`` (J), ``learning_stop_step`` (int or None) and
            ``theta_end`` (with ``theta_h`` [M, N_o]); a run folder's ``metrics/missions.json``.
        arrays: per training mission, in order: ``states`` [T+1, 6], ``actions`` [T, 3],
            ``theta_h`` [T, M, N_o] (after each step's update), optionally ``predictions``
            [T, M, N+1, 2] and ``stop_prediction`` [M, N+1, 2]; a run's ``records/mission_*.npz``.
        evaluation: ``{"initial": [...], "final": [...]}``, per evaluation mission a mapping
            with ``cost``; a run's ``metrics/evaluation.json``.
        theta_h_initial: theta^h before the first update (the configuration's ``theta.theta_h``).
        a_min, a_max: the thrust bounds (default: Cybership II's).
        shown: the missions (numbered from 1) drawn in (b)-(d); the paper shows 1, 3, 5, 7.
        only: the names of :data:`FIGURE_NAMES` to draw (None: all).  (a)-(e) need the
            training missions alone, (f) also the evaluation: a run draws (a)-(e) while its
            evaluation runs.
    """
    unknown = set(only or ()) - set(FIGURE_NAMES)
    if unknown:
        raise ValueError(f"only: unknown figure names {sorted(unknown)}; the figures are {FIGURE_NAMES}")
    if not missions or len(missions) != len(arrays):
        raise ValueError(f"need one arrays entry per mission, got {len(missions)} missions and {len(arrays)} arrays")
    if a_min is None or a_max is None:
        from torchship.vessel import CyberShip2

        vessel = CyberShip2()
        a_min, a_max = vessel.a_min, vessel.a_max
    out = Path(out_dir)
    paths = [out / name for name in FIGURE_NAMES]
    n = len(missions)
    colors = mission_colors(n)
    chosen = [i for i in shown if 1 <= i <= n] or [1]
    label = {i: f"mission {i}" for i in range(1, n + 1)}
    stop = {label[i]: missions[i - 1].get("learning_stop_step") for i in range(1, n + 1)}
    mission1 = Mission.from_dict(missions[0]["mission"])
    dt = mission1.dt

    a1, s1 = arrays[0], stop[label[1]]
    th1 = a1["theta_h"]
    theta_at_stop = th1[min(s1, len(th1)) - 1] if (s1 is not None and s1 > 0) else (
        th1[-1] if len(th1) else theta_h_initial)
    drawn = [p for p in paths if only is None or p.name in only]
    if paths[0] in drawn:
        plot_learning_mission(mission1, a1["states"], a1.get("predictions"), s1, a1.get("stop_prediction"),
                              path=paths[0], theta_h=theta_at_stop, theta_h_initial=theta_h_initial)
    sub = lambda key: {label[i]: arrays[i - 1][key] for i in chosen}  # noqa: E731
    sub_colors = [colors[i - 1] for i in chosen]
    if paths[1] in drawn:
        plot_paths(mission1, sub("states"), path=paths[1], colors=sub_colors,
                   theta_h={label[i]: missions[i - 1]["theta_end"]["theta_h"] for i in chosen})
    if paths[2] in drawn:
        plot_velocities(sub("states"), dt, path=paths[2], stop_steps=stop, colors=sub_colors)
    if paths[3] in drawn:
        plot_thrusts(sub("actions"), dt, a_min, a_max, path=paths[3], stop_steps=stop, colors=sub_colors)
    if paths[4] in drawn:
        plot_theta_h({label[i]: arrays[i - 1]["theta_h"] for i in range(1, n + 1)}, path=paths[4],
                     initial=theta_h_initial, stop_steps=stop, colors=colors)
    if paths[5] in drawn:
        ev = None
        if evaluation and evaluation.get("initial") and evaluation.get("final"):
            ev = {"initial theta": [r["cost"] for r in evaluation["initial"]],
                  "learned theta": [r["cost"] for r in evaluation["final"]]}
        plot_performance([m["cost"] for m in missions], path=paths[5], evaluation=ev, dt=dt)
    return drawn
