"""The paper's figures of a learning run, (a)-(f) (Figs. "result1" .. "result5"), and the TD
errors' figure of ``scripts/run_stats.py``, each from plain arrays of the run's missions.

One function per figure, each drawing a whole figure (and writing it if given a path); the
maps among them are composed from :mod:`torchship.plotting.maps`' layers, and
:func:`~torchship.plotting.experiment.plot_experiment` draws them all from a run's records.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.legend_handler import HandlerTuple
from matplotlib.lines import Line2D
from matplotlib.patches import Patch, Rectangle

from torchship.environment import Mission
from torchship.metrics import paired_improvement
from torchship.mpc.parameters import tightening_scale
from torchship.plotting._base import (
    ArrayLike,
    _finish,
    _np,
    _proxy,
    _tag,
    _theta_text,
    _trim_width,
    mission_colors,
    new_figure,
    sideslip_deg,
    to_plot_coords,
)
from torchship.plotting.maps import (
    _draw_path,
    _extent,
    _legend_below,
    _map_axes,
    draw_current,
    draw_obstacles,
    draw_start_target,
    draw_tightened,
)

_NOMINAL_COLOR, _FAILURE_COLOR = "tab:green", "tab:red"
SCENARIO_NAMES = ("nominal", "f2 failed", "f3 failed")


def _break_at_wraps(t: np.ndarray, angle_deg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(t, angle) with a NaN point between two samples more than 180 deg apart: an angle in
    (-180, 180] that crosses +-180 jumps by ~360 deg, which a line would draw as a vertical
    stroke across the panel; the jump is the wrap, not a motion."""
    finite = np.flatnonzero(np.isfinite(angle_deg))
    jumps = finite[1:][np.abs(np.diff(angle_deg[finite])) > 180.0]
    if not jumps.size:
        return t, angle_deg
    return np.insert(t, jumps, 0.5 * (t[jumps - 1] + t[jumps])), np.insert(angle_deg, jumps, np.nan)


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
