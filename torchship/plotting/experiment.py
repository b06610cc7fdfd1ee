"""All of a learning run's figures at once: :func:`plot_experiment` reads the missions' records
(as a run folder stores them) and draws the paper's figures (a)-(f) into one folder.

Apart from the figures themselves because it alone knows the records' layout (which keys
hold the states, the stop step, theta at a mission's end); the figures take plain arrays.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from torchship.environment import Mission
from torchship.plotting._base import ArrayLike, mission_colors
from torchship.plotting.figures import (
    plot_learning_mission,
    plot_paths,
    plot_performance,
    plot_theta_h,
    plot_thrusts,
    plot_velocities,
)

#: the figure files :func:`plot_experiment` writes, in the paper's order (a)-(f)
FIGURE_NAMES = ("a_mission1_predictions.png", "b_paths.png", "c_velocities.png", "d_thrusts.png",
                "e_theta_h.png", "f_performance.png")
#: the figures drawn from the training missions alone, (a)-(e): (f) needs the evaluation
TRAINING_FIGURES = FIGURE_NAMES[:5]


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
