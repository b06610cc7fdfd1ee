"""A run's result: ``summary.json`` (:func:`make_summary`), the few lines ``torchship-train``
ends with (:func:`result_text`), and the statistics of the evaluation, for one run and for
several seeds.

J is a mission's closed-loop cost: lower is better.  The evaluation's mean J of each theta
comes with a 95 % percentile-bootstrap interval over the evaluation missions, the improvement
1 - mean J(learned) / mean J(initial) (> 0: the learned theta is cheaper) with a 95 %
percentile-bootstrap interval over the same missions resampled in pairs (each mission is run
with both thetas, so the pairs carry the missions' difficulty out of the comparison).  Both are
percentiles of means of the data, so neither leaves the data's range.

Over several seeds (:func:`pooled_improvement_ci`) the statistic is the mean over the seeds of
each seed's improvement, and its interval comes from one of two resamplings: the missions
within each seed (the seeds' learned thetas held fixed: how sure the evaluation is of them),
or the seeds and then the missions within each drawn seed (also the spread between training
runs: how sure one is of the method).  :func:`gap_closed` puts a learned theta between the
initial theta and the oracle's best.  Every bootstrap has a fixed seed: the same numbers give
the same interval.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from torchship.environment import Mission
from torchship.metrics import paired_improvement
from trainers.config import Config, tightening_clearance
from trainers.records import MissionRecord

__all__ = ["mean_ci", "relative_improvement", "improvement_ci", "pooled_improvement_ci", "gap_closed",
           "format_duration", "improvement_text", "result_text", "make_summary", "HOW_TO_READ"]

BOOTSTRAP_SAMPLES = 10_000


def mean_ci(xs: Sequence[float], level: float = 0.95, seed: int = 0,
            samples: int = BOOTSTRAP_SAMPLES) -> tuple[float, float] | None:
    """Percentile-bootstrap interval for the mean of ``xs`` (fixed ``seed``); None for fewer
    than 2 values.  Each replicate is a mean of the values, so the interval stays within their
    range: a t-interval over 2 missions' costs reached below zero."""
    x = np.asarray(xs, dtype=float)
    if x.size < 2:
        return None
    rng = np.random.default_rng(seed)
    boot = x[rng.integers(0, x.size, size=(samples, x.size))].mean(axis=1)
    lo, hi = np.quantile(boot, [0.5 - level / 2, 0.5 + level / 2])
    return float(lo), float(hi)


def relative_improvement(initial: Sequence[float], learned: Sequence[float]) -> float:
    """1 - mean(learned) / mean(initial): the summary's ``improvement_eval``."""
    return 1.0 - float(np.mean(learned)) / float(np.mean(initial))


def improvement_ci(initial: Sequence[float], learned: Sequence[float], level: float = 0.95,
                   seed: int = 0) -> tuple[float, float] | None:
    """Percentile-bootstrap interval of 1 - mean(learned) / mean(initial), missions resampled
    in pairs (fixed ``seed``: the same run prints the same interval); None for < 2 pairs.
    Figure f draws the same interval (:func:`torchship.metrics.paired_improvement`)."""
    if len(initial) < 2 or len(initial) != len(learned):
        return None
    return paired_improvement(initial, learned, level=level, seed=seed, n_boot=BOOTSTRAP_SAMPLES)["ci"]


def pooled_improvement_ci(initial: Sequence[Sequence[float]], learned: Sequence[Sequence[float]],
                          level: float = 0.95, seed: int = 0, resample: str = "missions",
                          samples: int = BOOTSTRAP_SAMPLES) -> tuple[float, float] | None:
    """Paired percentile-bootstrap interval of the mean over seeds of each seed's improvement
    1 - mean J(learned) / mean J(initial).

    Args:
        initial: Per seed, J of each evaluation mission under the initial theta.
        learned: The same under the learned theta (the same missions in the same order: a
            mission's two costs stay together in every draw).
        level: Coverage of the interval.
        seed: Seed of the resampling (the same inputs give the same interval).
        resample: ``"missions"``: each seed's missions are resampled on their own, the seeds kept (the
            uncertainty of evaluating these learned thetas on finitely many missions);
            ``"seeds"``: the seeds are drawn with replacement, then the missions of each drawn
            seed (adds the spread between training runs; needs the same number of missions per
            seed).
        samples: Bootstrap replicates.

    Returns:
        (low, high), or None when there is nothing to resample: fewer than 2 missions in a seed
        (``"missions"``), fewer than 2 seeds (``"seeds"``).
    """
    ji = [np.asarray(x, dtype=float) for x in initial]
    jl = [np.asarray(x, dtype=float) for x in learned]
    if not ji or len(ji) != len(jl) or any(a.shape != b.shape or a.ndim != 1 for a, b in zip(ji, jl)):
        raise ValueError("initial and learned must hold, per seed, equally long 1-D lists of costs")
    rng = np.random.default_rng(seed)
    if resample == "missions":
        if min(a.size for a in ji) < 2:
            return None
        per_seed = np.zeros(samples)
        for a, b in zip(ji, jl):
            idx = rng.integers(0, a.size, size=(samples, a.size))
            per_seed += 1.0 - b[idx].mean(axis=1) / a[idx].mean(axis=1)
        stats_ = per_seed / len(ji)
    elif resample == "seeds":
        if len(ji) < 2:
            return None
        if len({a.size for a in ji}) != 1:
            raise ValueError("resample='seeds' needs the same number of missions in every seed")
        A, B = np.stack(ji), np.stack(jl)  # [seeds, missions]
        s, k = A.shape
        seeds = rng.integers(0, s, size=(samples, s, 1))
        missions = rng.integers(0, k, size=(samples, s, k))
        stats_ = (1.0 - B[seeds, missions].mean(axis=2) / A[seeds, missions].mean(axis=2)).mean(axis=1)
    else:
        raise ValueError(f"resample must be 'missions' or 'seeds', got {resample!r}")
    lo, hi = np.quantile(stats_, [0.5 - level / 2, 0.5 + level / 2])
    return float(lo), float(hi)


def gap_closed(J0: float, J_learned: float, J_star: float) -> float | None:
    """The share of the oracle's gain learning got: (J0 - J_learned) / (J0 - J_star).

    1 means learning reached the oracle's best J, 0 the initial theta's, < 0 worse than the
    start, > 1 better than the oracle's best (it searched a grid over part of theta).  None
    when J0 == J_star: the oracle found nothing better than the initial theta, so there is no
    gap to close and no share of it.  An oracle above J0 cannot come from the same missions
    (the initial theta is one of its candidates): ValueError.
    """
    if J_star > J0:
        raise ValueError(f"J_star = {J_star} above J0 = {J0}: the oracle's J must include the initial theta's "
                         "on the same missions")
    if J_star == J0:
        return None
    return (J0 - J_learned) / (J0 - J_star)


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
        lines.append(f"  evaluation   mean J (closed-loop cost: lower is better) over {k} mission(s), learning off"
                     + (", 95 % bootstrap interval" if k >= 2 else "") + ":")
        lines.append(f"                 initial theta {np.mean(ev_i):.0f}{_interval(mean_ci(ev_i), '{:.0f}')}")
        lines.append(f"                 learned theta {np.mean(ev_f):.0f}{_interval(mean_ci(ev_f), '{:.0f}')}")
        median = summary.get("improvement_eval_median")
        lines.append(f"  improvement  {improvement_text(summary['improvement_eval'], _headline_ci(summary))} "
                     "of the mean J (> 0: the learned theta is cheaper, < 0: dearer)"
                     + ("" if median is None or k < 2 else f"; paired median {100 * median:+.1f} %"))
        arrived = (sum(summary.get("eval_arrived_initial", [])), sum(summary.get("eval_arrived_final", [])))
        lines.append(f"  arrived      initial theta {arrived[0]}/{k}, learned theta {arrived[1]}/{k}"
                     + (" (the rest stopped at the time limit)" if min(arrived) < k else ""))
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


def improvement_text(improvement: float, ci: Sequence[float] | None) -> str:
    """The headline as the console and figure f print it: ``"-3.5 % [-13.9, +2.2] %"``."""
    return f"{100 * improvement:+.1f} %" + ("" if ci is None else f" [{100 * ci[0]:+.1f}, {100 * ci[1]:+.1f}] %")


def _headline_ci(summary: Mapping[str, Any]) -> tuple[float, float] | None:
    """summary.json's interval of the improvement; computed for a summary written without it."""
    if "improvement_eval_ci95" in summary:
        ci = summary["improvement_eval_ci95"]
        return None if ci is None else (ci[0], ci[1])
    return improvement_ci(summary.get("eval_cost_initial") or [], summary.get("eval_cost_final") or [])


def _range(rows: Any) -> str:
    a = np.asarray(rows, dtype=float)
    lo, hi = float(a.min()), float(a.max())
    return f"{lo:.3f}" if math.isclose(lo, hi, abs_tol=5e-4) else f"{lo:.3f}..{hi:.3f}"


# ---------------------------------------------------------------------- summary.json
def _rollouts(rec: MissionRecord) -> list[dict[str, Any]]:
    """A training mission's rollouts' summaries: its own and, for paired rollouts (SPSA), the
    theta- rollout's."""
    return [rec.summary()] + ([] if rec.paired is None else [rec.paired])


#: summary.json's own key to its numbers
HOW_TO_READ = {
    "J": "a mission's closed-loop cost sum_k L(s_k, a_k) (time, energy, the obstacles' danger zones): lower is better",
    "improvement_eval": "1 - mean J(learned theta) / mean J(initial theta) on the same evaluation missions: "
                        "> 0 the learned theta is cheaper (better), < 0 dearer (worse)",
    "improvement_eval_ci95": "its 95 % percentile-bootstrap interval, the missions resampled in pairs",
}


def make_summary(
    config: Config,
    records: Sequence[MissionRecord],
    eval_initial: Sequence[MissionRecord],
    eval_final: Sequence[MissionRecord],
    counts: Mapping[str, int],
    wall_time: Mapping[str, float],
    theta_initial: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """summary.json: the paper's numbers and a fair evaluation.

    ``improvement_paper`` = 1 - J_last / J_first over the training missions (each mission has
    its own current and wind, so it mixes learning with the missions' difficulty);
    (for paired rollouts, SPSA: the first pair's and the last pair's mean J);
    ``improvement_eval`` = 1 - mean J(learned theta) / mean J(initial theta) on the same K
    evaluation missions (own seeds) with learning and exploration off;
    ``improvement_eval_median`` = the median over those missions of 1 - J_learned / J_initial,
    mission by mission: one mission that stalls or loops (2-5x the others' J) moves the mean
    ratio by tens of percent, the paired median by little.  A training mission of paired
    rollouts (SPSA) counts the solves, failed solves, collisions and clearance of both
    rollouts; its ``mission_costs``, ``mission_steps`` and ``mission_arrived`` entries are the
    theta+ rollout's, ``paired_costs``, ``paired_steps`` and ``paired_arrived`` the theta- one's.
    """
    costs = [r.cost for r in records]
    pair_means = [r.cost if r.paired is None else 0.5 * (r.cost + r.paired["cost"]) for r in records]
    rollouts = [_rollouts(r) for r in records]
    steps = sum(x["steps"] for rs in rollouts for x in rs)
    solves = {k: sum(x["solves"][k] for rs in rollouts for x in rs) for k in ("value", "q", "terminal")}
    learn_steps = sum(1 for r in records for s in r.steps if s.phase == "learn")
    term_steps = steps - learn_steps
    learn_solves = sum(s.solves for r in records for s in r.steps if s.phase == "learn")
    ev_i, ev_f = [r.cost for r in eval_initial], [r.cost for r in eval_final]
    # theta^h before any update (the first step's record is after the first update)
    theta0 = None if theta_initial is None else torch.as_tensor(theta_initial["theta_h"]).tolist()

    def mean(xs: Sequence[float]) -> float | None:
        return float(np.mean(xs)) if xs else None

    def min_clear(rs: Sequence[MissionRecord]) -> float | None:
        return float(min(r.min_clearance for r in rs)) if rs else None

    out: dict[str, Any] = {
        "missions": len(records),
        "mission_seeds": [r.mission["seed"] for r in records],
        "mission_costs": costs,
        "mission_steps": [r.num_steps for r in records],
        "mission_arrived": [r.terminated for r in records],
        "learning_stop_steps": [r.learning_stop_step for r in records],
        "improvement_paper": (1.0 - pair_means[-1] / pair_means[0]) if len(costs) >= 2 else None,
        "eval_seeds": [r.mission["seed"] for r in eval_initial],
        "eval_cost_initial": ev_i,
        "eval_cost_final": ev_f,
        "eval_cost_initial_mean": mean(ev_i),
        "eval_cost_final_mean": mean(ev_f),
        "improvement_eval": (1.0 - float(np.mean(ev_f)) / float(np.mean(ev_i))) if ev_i and ev_f else None,
        "improvement_eval_median": (float(np.median(1.0 - np.asarray(ev_f) / np.asarray(ev_i)))
                                    if ev_i and len(ev_f) == len(ev_i) else None),
        # the headline's interval, the one the console and figure f give
        "improvement_eval_ci95": None if (ci := improvement_ci(ev_i, ev_f)) is None else list(ci),
        "how_to_read": HOW_TO_READ,
        "eval_arrived_initial": [r.terminated for r in eval_initial],
        "eval_arrived_final": [r.terminated for r in eval_final],
        "solves": solves,
        "solves_per_step": sum(solves.values()) / max(steps, 1),
        "solves_per_learning_step": learn_solves / max(learn_steps, 1),
        "solves_per_terminal_step": solves["terminal"] / max(term_steps, 1),
        "solve_failures": sum(x["solve_failures"] for rs in rollouts for x in rs),
        "eval_solves_per_step": (sum(sum(r.solves.values()) for r in [*eval_initial, *eval_final])
                                 / max(sum(r.num_steps for r in [*eval_initial, *eval_final]), 1)),
        "eval_solve_failures": sum(r.solve_failures for r in [*eval_initial, *eval_final]),
        "updates": dict(counts),
        "collisions": sum(x["collisions"] for rs in rollouts for x in rs),
        "collisions_per_mission": [sum(x["collisions"] for x in rs) for rs in rollouts],
        "eval_collisions": {"initial": sum(r.collisions for r in eval_initial),
                            "final": sum(r.collisions for r in eval_final)},
        "min_clearance": float(min(x["min_clearance"] for rs in rollouts for x in rs)) if records else None,
        "min_clearance_per_mission": [min(x["min_clearance"] for x in rs) for rs in rollouts],
        "eval_min_clearance": {"initial": min_clear(eval_initial), "final": min_clear(eval_final)},
        "theta_h_initial": theta0,
        "theta_h_final": records[-1].theta_end["theta_h"] if records else None,
        "theta_final": records[-1].theta_end if records else None,
        "wall_time": dict(wall_time),
    }
    if any(r.paired is not None for r in records):
        for key, field in (("paired_costs", "cost"), ("paired_steps", "steps"), ("paired_arrived", "terminated")):
            out[key] = [None if r.paired is None else r.paired[field] for r in records]
    if records:
        mission = Mission.from_dict(records[0].mission)
        out["initial_tightening_clearance_m"] = tightening_clearance(mission, config.theta.theta_h)
        if out["theta_h_final"] is not None:
            out["final_tightening_clearance_m"] = tightening_clearance(mission, out["theta_h_final"])
    return out
