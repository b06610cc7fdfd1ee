"""The few lines ``torchship-train`` ends with: a run's result, read from its ``summary.json``.

The evaluation's mean closed-loop cost J of each theta comes with a 95 % t-interval over the
evaluation missions, the improvement 1 - mean J(learned) / mean J(initial) with a 95 %
percentile-bootstrap interval over the same missions resampled in pairs (each mission is run
with both thetas, so the pairs carry the missions' difficulty out of the comparison).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["mean_ci", "improvement_ci", "format_duration", "result_text"]

BOOTSTRAP_SAMPLES = 10_000


def mean_ci(xs: Sequence[float], level: float = 0.95) -> tuple[float, float] | None:
    """Student-t interval for the mean of ``xs``; None for fewer than 2 values."""
    x = np.asarray(xs, dtype=float)
    if x.size < 2:
        return None
    from scipy import stats

    half = stats.t.ppf(0.5 + level / 2, x.size - 1) * x.std(ddof=1) / math.sqrt(x.size)
    return float(x.mean() - half), float(x.mean() + half)


def improvement_ci(initial: Sequence[float], learned: Sequence[float], level: float = 0.95,
                   seed: int = 0) -> tuple[float, float] | None:
    """Percentile-bootstrap interval of 1 - mean(learned) / mean(initial), missions resampled
    in pairs (fixed ``seed``: the same run prints the same interval); None for < 2 pairs."""
    a, b = np.asarray(initial, dtype=float), np.asarray(learned, dtype=float)
    if a.size < 2 or a.size != b.size:
        return None
    idx = np.random.default_rng(seed).integers(0, a.size, size=(BOOTSTRAP_SAMPLES, a.size))
    ratios = 1.0 - b[idx].mean(axis=1) / a[idx].mean(axis=1)
    lo, hi = np.quantile(ratios, [0.5 - level / 2, 0.5 + level / 2])
    return float(lo), float(hi)


def format_duration(seconds: float) -> str:
    """``"3 min 12 s"``, ``"42 s"``, ``"1 h 05 min"``."""
    s = int(round(seconds))
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} min {s % 60} s"
    return f"{s // 3600} h {(s % 3600) // 60:02d} min"


def _interval(ci: tuple[float, float] | None, fmt: str) -> str:
    return "" if ci is None else f" [{fmt.format(ci[0])}, {fmt.format(ci[1])}]"


def result_text(summary: Mapping[str, Any], folder: str | Path, learned: Sequence[str] = ()) -> str:
    """Human-readable result of a run (``summary.json``'s numbers, rounded for reading)."""
    ev_i, ev_f = summary.get("eval_cost_initial") or [], summary.get("eval_cost_final") or []
    costs = summary["mission_costs"]
    lines = [f"Result ({folder})"]
    what = " and ".join({"theta_h": "theta^h", "terminal": "the terminal weights",
                         "state_weights": "the stage weights"}.get(p, p) for p in learned) or "theta"
    lines.append(f"  learned      {what} over {len(costs)} training mission(s), J {costs[0]:.0f} (first) "
                 f"-> {costs[-1]:.0f} (last)")
    if ev_i and ev_f:
        k = len(ev_i)
        lines.append(f"  evaluation   mean J over {k} mission(s), learning off"
                     + (", 95 % CI" if k >= 2 else "") + ":")
        lines.append(f"                 initial theta {np.mean(ev_i):.0f}{_interval(mean_ci(ev_i), '{:.0f}')}")
        lines.append(f"                 learned theta {np.mean(ev_f):.0f}{_interval(mean_ci(ev_f), '{:.0f}')}")
        ci = improvement_ci(ev_i, ev_f)
        ci_text = "" if ci is None else f" [{100 * ci[0]:.1f}, {100 * ci[1]:.1f}] %"
        median = summary.get("improvement_eval_median")
        lines.append(f"  improvement  {100 * summary['improvement_eval']:.1f} %{ci_text} of the mean J"
                     + ("" if median is None or k < 2 else f"; paired median {100 * median:.1f} %"))
        arrived = (sum(summary.get("eval_arrived_initial", [])), sum(summary.get("eval_arrived_final", [])))
        lines.append(f"  arrived      initial theta {arrived[0]}/{k}, learned theta {arrived[1]}/{k} "
                     "(the rest hit the time limit)")
    ec = summary.get("eval_collisions") or {}
    clear = summary.get("min_clearance")
    lines.append(f"  collisions   {summary['collisions']} in training, {ec.get('initial', 0)} / {ec.get('final', 0)} "
                 "in the evaluation (initial / learned)"
                 + ("" if clear is None else f"; min clearance in training {clear:.2f} m"))
    th0, th1 = summary.get("theta_h_initial"), summary.get("theta_h_final")
    if th0 is not None and th1 is not None:
        lines.append(f"  theta^h      {_range(th0)} -> {_range(th1)} (all scenarios and obstacles)")
    wall = summary.get("wall_time") or {}
    if "train_s" in wall:
        total = wall["train_s"] + wall.get("eval_s", 0.0)
        lines.append(f"  wall time    {format_duration(total)} (training {format_duration(wall['train_s'])}, "
                     f"evaluation {format_duration(wall.get('eval_s', 0.0))})")
    lines.append(f"  files        {folder}/summary.json, metrics/, figures/ (tensorboard --logdir {folder}/tb)")
    return "\n".join(lines)


def _range(rows: Any) -> str:
    a = np.asarray(rows, dtype=float)
    lo, hi = float(a.min()), float(a.max())
    return f"{lo:.3f}" if math.isclose(lo, hi, abs_tol=5e-4) else f"{lo:.3f}..{hi:.3f}"
