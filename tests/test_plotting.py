"""torchship.plotting: what the figures show, not only that they render."""

from __future__ import annotations

import math

import numpy as np
import pytest
from matplotlib.lines import Line2D

from torchship import plotting
from torchship.environment import Mission

M, NO, N = 3, 2, 5  # scenarios, obstacles, a short horizon for synthetic predictions


@pytest.fixture(scope="module")
def mission() -> Mission:
    return Mission.paper(seed=0)


def _run(mission: Mission, n_missions: int = 3, steps: int = 40, seed: int = 0):
    """Synthetic records of a learning run in the shapes a run folder holds."""
    rng = np.random.default_rng(seed)
    missions, arrays = [], []
    theta = np.ones((M, NO))
    for i in range(n_missions):
        t = np.linspace(0.0, 1.0, steps + 1)
        start, target = mission.start[:2].numpy(), mission.target.numpy()
        pos = start + t[:, None] * (target - start) + np.stack((0 * t, -3 * np.sin(np.pi * t)), axis=-1)
        speed = np.full(steps + 1, 0.8)
        speed[0] = speed[-1] = 0.0  # at rest at both ends
        states = np.concatenate((pos, np.zeros((steps + 1, 1)), speed[:, None], 0.1 * speed[:, None],
                                 np.zeros((steps + 1, 1))), axis=1)
        th = theta - np.cumsum(rng.uniform(0, 2e-3, (steps, M, NO)), axis=0)
        stop = steps - 10
        th[stop:] = th[stop - 1]  # theta^h does not move after learning stops
        theta = th[-1]
        pred = pos[:steps, None, None, :] + np.linspace(0, 3, N + 1)[None, None, :, None] * np.array([1.0, 0.3])
        pred = np.broadcast_to(pred, (steps, M, N + 1, 2)).copy()
        arrays.append({"states": states, "actions": rng.uniform([-2, 0, 0], [2, 8, 8], (steps, 3)),
                       "theta_h": th, "predictions": pred, "stop_prediction": pred[stop]})
        missions.append({"mission": mission.to_dict(), "cost": 2500.0 + 100 * i, "learning_stop_step": stop,
                         "theta_end": {"theta_h": th[-1].tolist()}})
    evaluation = {"initial": [{"cost": c} for c in (2600.0, 2700.0, 3100.0, 2500.0)],
                  "final": [{"cost": c} for c in (2550.0, 2720.0, 2500.0, 2500.0)]}
    return missions, arrays, evaluation


def _explained(fig) -> set[str]:
    """Every legend text and colour-bar label of the figure."""
    texts: set[str] = set()
    for leg in [*fig.legends, *(ax.get_legend() for ax in fig.axes)]:
        if leg is not None:
            texts |= {t.get_text() for t in leg.get_texts()}
    every = [*fig.axes, *(c for ax in fig.axes for c in ax.child_axes)]  # a colour bar may sit beside its map
    texts |= {ax.get_ylabel() for ax in every if getattr(ax, "_colorbar", None) is not None}
    return texts


def _empty_width(fig) -> float:
    """Inches of the figure's width that no axes (with its labels), colour bar or legend covers."""
    fig.canvas.draw()
    r = fig.canvas.get_renderer()
    boxes = [ax.get_tightbbox(r) for ax in fig.axes] + [leg.get_window_extent(r) for leg in fig.legends]
    covered = np.zeros(int(fig.bbox.width) + 1, dtype=bool)
    for b in boxes:
        covered[max(int(b.x0), 0):max(int(math.ceil(b.x1)), 0)] = True
    return float((~covered).sum()) / fig.dpi


def _unexplained(fig) -> list[str]:
    """Data artists whose gid names no legend entry or colour bar (see plotting's docstring)."""
    texts, bad = _explained(fig), []
    for ax in fig.axes:
        if getattr(ax, "_colorbar", None) is not None:
            continue
        for a in [*ax.lines, *ax.patches, *ax.collections, *ax.images]:
            if a.get_gid() not in texts:
                bad.append(f"{type(a).__name__} gid={a.get_gid()!r}")
    return bad


# ---------------------------------------------------------------------- computations
def test_tightened_radii_follow_from_theta_h(mission):
    theta = np.array([[0.5, 1.0], [0.2, 0.3], [0.0, 0.0]])
    r = plotting.tightened_radii(mission, theta)
    for j, obs in enumerate(mission.obstacles):  # h + theta <= 0 <=> |z|^2 >= 1 + theta
        assert r[j] == pytest.approx(obs.inflated_radii.numpy() * math.sqrt(1 + theta[0, j]))
    assert plotting.tightened_radii(mission, 0.0) == pytest.approx(
        np.array([o.inflated_radii.tolist() for o in mission.obstacles]))
    # a point on the tightened boundary has h = -theta
    obs, th = mission.obstacles[0], theta[0, 0]
    p = obs.center.numpy() + np.array([r[0, 0], 0.0])
    import torch

    assert float(obs.h(torch.as_tensor(p))) == pytest.approx(-th)


def test_sideslip_is_masked_where_the_ship_is_nearly_at_rest():
    s = np.zeros((5, 6))
    s[:, 3] = [0.0, 1e-3, 0.05, 0.5, -0.6]
    s[:, 4] = [0.0, -2e-3, 0.05, 0.5, 0.0]
    beta = plotting.sideslip_deg(s, min_speed=0.1)
    assert np.isnan(beta[:3]).all()  # speeds 0, 0.002, 0.07 m/s
    assert beta[3] == pytest.approx(45.0) and beta[4] == pytest.approx(180.0)
    # the figure draws exactly that
    fig = plotting.plot_velocities({"m": s}, 0.5, min_speed=0.1)
    (line,) = fig.axes[3].get_lines()
    assert np.array_equal(np.isnan(line.get_ydata()), np.isnan(beta))


def test_sideslip_across_180_deg_is_no_vertical_stroke():
    s = np.zeros((6, 6))
    s[:, 3] = -0.6  # backwards, the sway changing sign: beta runs 170 -> 180 -> -170
    s[:, 4] = [0.2, 0.1, 0.02, -0.02, -0.1, -0.2]
    beta = plotting.sideslip_deg(s)
    fig = plotting.plot_velocities({"m": s}, 0.5)
    (line,) = fig.axes[3].get_lines()
    y, x = np.asarray(line.get_ydata(), dtype=float), np.asarray(line.get_xdata(), dtype=float)
    drawn = ~np.isnan(y)
    assert np.array_equal(y[drawn], beta)  # every angle is drawn, as it is
    assert np.array_equal(x[drawn], np.arange(6) * 0.5)
    segments = np.split(y, np.flatnonzero(~drawn))
    assert all((np.abs(np.diff(seg[~np.isnan(seg)])) < 180.0).all() for seg in segments)
    assert np.isnan(y).sum() == 1  # one break, at the wrap between 2 and 3
    assert x[np.isnan(y)][0] == pytest.approx(1.25)


def test_velocities_note_sits_above_the_sideslip_panel_not_on_its_curves():
    s = np.zeros((5, 6))
    s[:, 3], s[:, 4] = 0.5, [0.0, 0.6, 0.6, 0.6, 0.0]
    fig = plotting.plot_velocities({"m": s}, 0.5)
    ax = fig.axes[3]
    assert len(ax.texts) == 0  # nothing written inside the data area
    assert "not drawn where the speed is below" in ax.get_title(loc="left")


def test_mission_colours_darken_monotonically():
    def luminance(c):
        return 0.2126 * c[0] + 0.7152 * c[1] + 0.0722 * c[2]

    lum = [luminance(c) for c in plotting.mission_colors(7)]
    assert all(a > b + 0.02 for a, b in zip(lum, lum[1:]))


def test_paired_improvement_matches_the_summary_and_brackets_the_median():
    ji, jf = [2600.0, 2700.0, 3100.0, 2500.0, 2800.0], [2550.0, 2720.0, 2500.0, 2500.0, 2900.0]
    r = plotting.paired_improvement(ji, jf)
    assert r["improvement_mean"] == pytest.approx(1 - np.mean(jf) / np.mean(ji))  # summary's improvement_eval
    assert r["median"] == pytest.approx(np.median(1 - np.array(jf) / np.array(ji)))  # improvement_eval_median
    lo, hi = r["ci"]
    assert lo <= r["improvement_mean"] <= hi and lo < hi  # the headline's interval
    from trainers.report import improvement_ci

    assert improvement_ci(ji, jf) == r["ci"]  # the console's, to the bit
    assert plotting.paired_improvement(ji, jf)["ci"] == r["ci"]  # a fixed seed
    same = plotting.paired_improvement([100.0, 200.0, 300.0], [90.0, 180.0, 270.0])
    assert same["ci"] == pytest.approx((0.1, 0.1)) and same["median"] == pytest.approx(0.1)
    with pytest.raises(ValueError):
        plotting.paired_improvement([1.0, 2.0], [1.0])


# ---------------------------------------------------------------------- figures
def test_learning_mission_draws_the_tightened_obstacles_and_explains_everything(mission):
    missions, arrays, _ = _run(mission, 1)
    a, stop = arrays[0], missions[0]["learning_stop_step"]
    theta = a["theta_h"][stop - 1]
    fig = plotting.plot_learning_mission(mission, a["states"], a["predictions"], stop, a["stop_prediction"],
                                         theta_h=theta, theta_h_initial=1.0)
    ax = fig.axes[0]
    tight = [p for p in ax.patches if p.get_gid() and p.get_gid().startswith("tightened")]
    assert len(tight) == NO
    r = plotting.tightened_radii(mission, theta)
    for p, (rx, ry) in zip(tight, r):
        assert (p.width, p.height) == pytest.approx((2 * ry, 2 * rx))  # east is horizontal
    assert _unexplained(fig) == []
    assert ax.images and ax.collections  # the current: speed map and arrows
    assert any("current" in t for t in _explained(fig))
    # the failure scenarios' dashed prediction has its own legend entry
    leg = ax.get_legend()
    dashed = {text.get_text(): (h.get_color(), h.get_linestyle())
              for h, text in zip(leg.legend_handles, leg.get_texts()) if isinstance(h, Line2D)}
    assert dashed["failure predictions where learning stopped"] == ("tab:red", "--")
    assert dashed["nominal prediction where learning stopped"] == ("tab:green", "--")


def test_maps_leave_no_empty_margins(mission):
    missions, arrays, _ = _run(mission)
    a, stop = arrays[0], missions[0]["learning_stop_step"]
    fig_a = plotting.plot_learning_mission(mission, a["states"], a["predictions"], stop, a["stop_prediction"],
                                           theta_h=a["theta_h"][stop - 1], theta_h_initial=1.0)
    states = {f"mission {i + 1}": x["states"] for i, x in enumerate(arrays)}
    fig_b = plotting.plot_paths(mission, states, theta_h={k: m["theta_end"]["theta_h"]
                                                          for k, m in zip(states, missions)})
    for fig in (fig_a, fig_b):
        assert _empty_width(fig) < 0.5
    r = fig_a.canvas.get_renderer()
    (ax,) = fig_a.axes
    (bar,) = ax.child_axes  # the colour bar right beside the map
    assert bar.get_window_extent(r).x0 - ax.get_window_extent(r).x1 < 0.3 * fig_a.dpi
    ax, axz = fig_b.axes  # the zoom right beside the map: the gap is the zoom's axis labels
    assert axz.get_tightbbox(r).x0 - ax.get_window_extent(r).x1 < 0.6 * fig_b.dpi


def test_every_figure_explains_every_drawn_item(mission):
    missions, arrays, evaluation = _run(mission)
    states = {f"mission {i + 1}": a["states"] for i, a in enumerate(arrays)}
    stops = {f"mission {i + 1}": m["learning_stop_step"] for i, m in enumerate(missions)}
    figs = {
        "map": plotting.plot_mission(mission, states, theta_h=0.5),
        "b": plotting.plot_paths(mission, states, theta_h={k: m["theta_end"]["theta_h"]
                                                          for k, m in zip(states, missions)}),
        "c": plotting.plot_velocities(states, 0.5, stop_steps=stops),
        "d": plotting.plot_thrusts({k: a["actions"] for k, a in zip(states, arrays)}, 0.5, [-2, 0, 0], [2, 8, 8],
                                   stop_steps=stops),
        "e": plotting.plot_theta_h({k: a["theta_h"] for k, a in zip(states, arrays)}, initial=1.0, stop_steps=stops),
        "f": plotting.plot_performance([m["cost"] for m in missions], dt=0.5,
                                       evaluation={"initial": [r["cost"] for r in evaluation["initial"]],
                                                   "learned": [r["cost"] for r in evaluation["final"]]}),
    }
    for name, fig in figs.items():
        assert _unexplained(fig) == [], name


def test_paths_are_in_sequential_colours_with_their_tightened_obstacles(mission):
    missions, arrays, _ = _run(mission)
    states = {f"mission {i + 1}": a["states"] for i, a in enumerate(arrays)}
    theta = {k: m["theta_end"]["theta_h"] for k, m in zip(states, missions)}
    fig = plotting.plot_paths(mission, states, theta_h=theta)
    ax = fig.axes[0]
    colors = plotting.mission_colors(len(states))
    paths = [l for l in ax.get_lines() if l.get_label().startswith("mission")]
    assert [tuple(l.get_color()) for l in paths] == [tuple(c) for c in colors]
    tight = [p for p in ax.patches if p.get_gid() and p.get_gid().startswith("tightened")]
    assert len(tight) == len(states) * NO
    last = tight[-NO:]
    r = plotting.tightened_radii(mission, theta["mission 3"])
    assert np.array([(p.width, p.height) for p in last]) == pytest.approx(2 * r[:, ::-1])
    # the zoom panel shows the obstacle whose theta^h moved most, on the side the paths pass
    zoom = fig.axes[1]
    spread = [np.ptp([m["theta_end"]["theta_h"][0][j] for m in missions]) for j in range(NO)]
    j = int(np.argmax(spread))
    assert zoom.get_title() == f"obstacle {j + 1}, zoomed"
    cy = mission.obstacles[j].center[1].item()
    assert zoom.get_xlim()[1] < cy  # the synthetic paths pass west of it


def test_theta_h_runs_over_all_missions_on_one_scale(mission):
    missions, arrays, _ = _run(mission, 3, steps=40)
    series = {f"mission {i + 1}": a["theta_h"] for i, a in enumerate(arrays)}
    stops = {f"mission {i + 1}": m["learning_stop_step"] for i, m in enumerate(missions)}
    fig = plotting.plot_theta_h(series, initial=1.0, stop_steps=stops)
    panels = [ax for ax in fig.axes if ax.get_title()]
    assert len(panels) == M * NO
    assert len({ax.get_ylim() for ax in panels}) == 1  # one y-scale
    lo, hi = panels[0].get_ylim()
    assert lo < min(float(a["theta_h"].min()) for a in arrays) and hi > 1.0
    lines = [l for l in panels[0].get_lines() if str(l.get_gid()).startswith("mission")]
    assert len(lines) == 3
    x = [l.get_xdata() for l in lines]
    assert x[0][0] == 0 and x[0][-1] == stops["mission 1"] - 1  # learning steps only
    for prev, nxt in zip(x, x[1:]):  # each mission continues where the previous one ended
        assert nxt[0] == prev[-1] and np.all(np.diff(nxt) == 1)
    assert x[-1][-1] == sum(stops.values()) - 1


def test_performance_puts_the_headline_numbers_on_the_figure(mission):
    ji, jf = [2600.0, 2700.0, 3100.0, 2500.0], [2550.0, 2720.0, 2500.0, 2500.0]
    fig = plotting.plot_performance([2752.0, 2585.0, 2747.0], evaluation={"initial": ji, "learned": jf}, dt=0.5)
    r = plotting.paired_improvement(ji, jf)
    text = " ".join(t.get_text() for ax in fig.axes for t in ax.texts)
    assert f"{100 * r['improvement_mean']:+.1f} %" in text
    assert f"paired median {100 * r['median']:+.1f} %" in text
    assert f"[{100 * r['ci'][0]:+.1f}, {100 * r['ci'][1]:+.1f}] %" in text
    ax2 = fig.axes[1]
    bars = [p for p in ax2.patches if p.get_gid() in ("learned theta cheaper", "learned theta dearer")]
    assert [p.get_height() for p in bars] == pytest.approx(100 * r["paired"])
    assert "%" in ax2.get_ylabel()


def test_plot_experiment_writes_the_six_figures(mission, tmp_path):
    missions, arrays, evaluation = _run(mission)
    paths = plotting.plot_experiment(missions, arrays, tmp_path / "figures", evaluation=evaluation,
                                     theta_h_initial=1.0)
    assert [p.name for p in paths] == list(plotting.FIGURE_NAMES)
    for p in paths:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 20_000
    with pytest.raises(ValueError, match="one arrays entry per mission"):
        plotting.plot_experiment(missions, arrays[:1], tmp_path / "x")
    # a subset: only those files are written (a run draws (a)-(e) while it evaluates)
    part = plotting.plot_experiment(missions, arrays, tmp_path / "part", only=plotting.FIGURE_NAMES[1:3])
    assert [p.name for p in part] == list(plotting.FIGURE_NAMES[1:3])
    assert sorted(p.name for p in (tmp_path / "part").iterdir()) == sorted(plotting.FIGURE_NAMES[1:3])
    with pytest.raises(ValueError, match="unknown figure names"):
        plotting.plot_experiment(missions, arrays, tmp_path / "x", only=["g_nothing.png"])


def test_theta_h_with_missions_that_never_learned():
    """A mission that hands over at once (learning_stop_step 0) adds no learning step."""
    series = {"mission 1": np.ones((10, M, NO)), "mission 2": 0.9 * np.ones((5, M, NO))}
    fig = plotting.plot_theta_h(series, initial=1.0, stop_steps={"mission 1": 0, "mission 2": None})
    lines = [l for l in fig.axes[0].get_lines() if str(l.get_gid()).startswith("mission")]
    assert [len(l.get_xdata()) for l in lines] == [0, 5]
    lo, hi = fig.axes[0].get_ylim()
    assert lo < 0.9 and hi > 1.0
    fig = plotting.plot_theta_h({"mission 1": np.ones((10, M, NO))}, initial=1.0, stop_steps={"mission 1": 0})
    assert fig.axes[0].get_ylim()[0] < 1.0 < fig.axes[0].get_ylim()[1]


def test_performance_gives_no_interval_for_one_mission():
    fig = plotting.plot_performance([900.0, 1000.0], evaluation={"initial": [954.0], "learned": [1039.0]})
    text = " ".join(t.get_text() for ax in fig.axes for t in ax.texts)
    assert "no interval" in text and "bootstrap" not in text
    assert fig.axes[1].get_title().endswith("1 mission")


def test_td_errors_figure_has_a_box_per_mission_and_its_scale(tmp_path):
    rng = np.random.default_rng(0)
    deltas = {str(k): rng.normal(0.0, k, 40) for k in (1, 2, 3)}
    costs = {k: np.full(40, 25.0) for k in deltas}
    fig = plotting.plot_td_errors(deltas, costs, tmp_path / "td.png")
    ax = fig.axes[0]
    assert (tmp_path / "td.png").stat().st_size > 0
    assert [t.get_text() for t in ax.get_xticklabels()] == ["1", "2", "3"]
    assert len(ax.collections) == 1 and ax.get_ylim()[1] >= 25.0  # the +-L band is drawn
    with pytest.raises(ValueError, match="same"):
        plotting.plot_td_errors(deltas, {"1": costs["1"]})
