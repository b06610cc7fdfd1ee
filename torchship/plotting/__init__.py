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

The modules: ``_base`` (pyplot-free figures, coordinates, colours, the small computations),
``maps`` (the map's layers and :func:`plot_mission`), ``figures`` ((a)-(f) and the TD errors'
figure) and ``experiment`` (:func:`plot_experiment`); every public name is here.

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
with their last reference.  Importing this package imports matplotlib: a process that must not
load it (a run's main process) imports it where it draws.
"""

from torchship.metrics import paired_improvement
from torchship.plotting._base import (
    mission_colors,
    new_figure,
    save_figure,
    sideslip_deg,
    tightened_radii,
    to_plot_coords,
)
from torchship.plotting.experiment import FIGURE_NAMES, TRAINING_FIGURES, plot_experiment
from torchship.plotting.figures import (
    SCENARIO_NAMES,
    plot_learning_mission,
    plot_paths,
    plot_performance,
    plot_td_errors,
    plot_theta_h,
    plot_thrusts,
    plot_velocities,
)
from torchship.plotting.maps import (
    draw_current,
    draw_obstacles,
    draw_start_target,
    draw_tightened,
    draw_trajectories,
    plot_mission,
)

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
    "TRAINING_FIGURES",
    "SCENARIO_NAMES",
]
