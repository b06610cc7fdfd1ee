"""The figures' plumbing: pyplot-free figures, the conversions every figure makes, and the
small computations they draw.

- :func:`new_figure`, :func:`save_figure`: a figure on the Agg canvas, written by suffix;
- :func:`to_plot_coords`: states (north x, east y, ...) as the plot's (east, north) arrays;
- :func:`mission_colors`: the early-to-late colours every per-mission figure shares;
- :func:`tightened_radii`, :func:`sideslip_deg`: what a figure draws, computed from plain arrays.

Kept apart from the map layers and the figures so that each of those imports one common base.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Union

import numpy as np
from matplotlib import colormaps
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from torch import Tensor

from torchship.environment import Mission
from torchship.mpc.parameters import tightened_radii as _tightened_radii

ArrayLike = Union[Tensor, np.ndarray, Sequence[Sequence[float]]]
Trajectories = Union[None, ArrayLike, Sequence[ArrayLike], Mapping[str, ArrayLike]]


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
    """Name what explains these artists (their legend entry); see the package's docstring."""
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


def _theta_text(theta_h: ArrayLike) -> str:
    th = _np(theta_h)
    th = th[0] if th.ndim == 2 else th.reshape(-1)
    return " / ".join(f"{t:.3f}" for t in th)

