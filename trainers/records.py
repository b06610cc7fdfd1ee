"""What a run records: one :class:`StepRecord` per control step and one :class:`MissionRecord`
per mission (training or evaluation).  Plain dataclasses of Python numbers and lists, so a
checkpoint stores them as dicts and a resumed run rebuilds them exactly (``from_dict``);
:func:`step_record` makes a step's record from its solves and update (the loop's only
conversion from tensors to these numbers).

Numbering: every file and message numbers missions from 1, as the paper and the progress
bars do (``steps.csv``'s ``mission``, ``missions.csv``'s ``number``, ``records/mission_001.npz``
is the first mission); in Python, ``MissionRecord.index`` and ``StepRecord.mission`` are the
0-based positions in the list of missions, and :attr:`MissionRecord.number` is ``index + 1``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # the step's solves and update, by their types only: records stay plain data
    from torch import Tensor

    from torchship.mpc import ScenarioTreeMPC, Solution
    from torchship.rl import UpdateResult

__all__ = ["StepRecord", "MissionRecord", "step_record"]


@dataclass
class StepRecord:
    """One control step. ``state`` is s_k (where a_k is applied); costs are L(s_k, a_k)'s parts.

    ``mission`` is the mission's 0-based index (its files number it from 1); ``delta`` is the
    TD error: of Q_theta (``trainer.method`` q, the update's delta) or of the DPG critic with
    its last fit (dpg: kappa L + gamma V_v(s+) - A_w(s, a) - V_v(s)), NaN where none was formed
    (terminal phase, evaluation, before DPG's first fit, a transition left out);
    ``update_applied`` says theta changed at this step (with DPG: a batch update),
    ``update_skipped`` why the step's sample or update was left out, ``grad_norm`` the norm of
    the step's gradient (DPG: of the estimate, at update steps; else NaN), and the ``q_*``
    fields are empty without a Q solve (DPG).  ``theta_h`` is after this step's update (in a
    paired rollout, SPSA: the theta^h the pair is centred on, not the perturbed one).
    ``prediction`` is the acting solve's scenario positions [M, N+1, 2] (None when predictions
    are not recorded).
    """

    mission: int
    step: int
    time: float
    phase: str  # "learn" | "eval" | "terminal"
    state: list[float]
    policy_action: list[float]
    action: list[float]
    cost: float
    cost_power: float
    cost_time: float
    cost_obstacle: float
    delta: float
    update_applied: bool
    update_skipped: str
    grad_norm: float
    theta_h: list[list[float]]
    v_status: str
    v_iterations: int
    v_time: float
    q_status: str
    q_iterations: int
    q_time: float
    solves: int
    policy_source: str  # "solve" | "plan" | "iterate" | "mid-range": see QLearningTrainer._act
    clearance: float
    collision: bool
    prediction: list | None = None
    v_restart: str = ""  # "" | "tried" | "taken": the V solve's cold restart (``restart_progress``)

    def scalars(self) -> dict[str, Any]:
        """Flat scalar columns (for CSV / TensorBoard); ``mission`` numbered from 1."""
        out: dict[str, Any] = {}
        for k, v in asdict(self).items():
            if k == "prediction":
                continue
            if k == "mission":
                v = v + 1
            if k == "state":
                out.update({f"s_{n}": x for n, x in zip(("x", "y", "psi", "u", "v", "r"), v)})
            elif k in ("action", "policy_action"):
                out.update({f"{k}_f{i + 1}": x for i, x in enumerate(v)})
            elif k == "theta_h":
                out.update({f"theta_h_{i + 1}_{j + 1}": x for i, row in enumerate(v) for j, x in enumerate(row)})
            else:
                out[k] = v
        return out


@dataclass
class MissionRecord:
    """One mission's closed loop: summary numbers and its steps.

    ``cost`` is the closed-loop performance J = sum_k L(s_k, a_k) over the whole mission
    (learning and terminal phases).  ``final_state`` is the last state reached.  ``paired``:
    a training mission of paired rollouts (SPSA) is the theta+ rollout's record, and this the
    theta- rollout's summary (cost, steps, collisions, ...); None otherwise.
    """

    index: int
    kind: str  # "train" | "eval"
    mission: dict[str, Any]
    steps: list[StepRecord]
    final_state: list[float]
    cost: float
    terminated: bool
    truncated: bool
    collisions: int
    min_clearance: float
    learning_stop_step: int | None
    stop_prediction: list | None
    theta_end: dict[str, Any]
    solves: dict[str, int]
    solve_failures: int
    updates: dict[str, int]
    wall_time: float
    paired: dict[str, Any] | None = None

    @property
    def num_steps(self) -> int:
        return len(self.steps)

    @property
    def number(self) -> int:
        """The mission's number in files and messages (from 1)."""
        return self.index + 1

    def summary(self) -> dict[str, Any]:
        """JSON-ready numbers (no per-step data); ``number`` from 1."""
        n = max(self.num_steps, 1)
        return {
            "number": self.number, "kind": self.kind, "seed": self.mission["seed"], "cost": self.cost,
            "steps": self.num_steps, "terminated": self.terminated, "truncated": self.truncated,
            "collisions": self.collisions, "min_clearance": self.min_clearance,
            "learning_stop_step": self.learning_stop_step, "solves": dict(self.solves),
            "solves_per_step": sum(self.solves.values()) / n, "solve_failures": self.solve_failures,
            "updates": dict(self.updates), "theta_end": self.theta_end, "final_state": self.final_state,
            "wall_time": self.wall_time,
            **({} if self.paired is None else {"paired": self.paired}),
        }

    def arrays(self) -> dict[str, np.ndarray]:
        """Stacked per-step arrays (states include the final one: [T+1, 6])."""
        st = self.steps
        out = {
            "states": np.array([s.state for s in st] + [self.final_state], dtype=float).reshape(-1, 6),
            "actions": np.array([s.action for s in st], dtype=float).reshape(-1, 3),
            "policy_actions": np.array([s.policy_action for s in st], dtype=float).reshape(-1, 3),
            "time": np.array([s.time for s in st], dtype=float),
            "cost": np.array([s.cost for s in st], dtype=float),
            "delta": np.array([s.delta for s in st], dtype=float),
            "theta_h": np.array([s.theta_h for s in st], dtype=float),
            "phase": np.array([s.phase for s in st]),
        }
        if st and st[0].prediction is not None:
            out["predictions"] = np.array([s.prediction for s in st], dtype=float)
        if self.stop_prediction is not None:
            out["stop_prediction"] = np.array(self.stop_prediction, dtype=float)
        return out

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> MissionRecord:
        d = dict(d)
        d["steps"] = [StepRecord(**s) for s in d["steps"]]
        return cls(**d)


def _restart_label(sol: Solution) -> str:
    if not sol.stats.restart:
        return ""
    return "taken" if sol.stats.restart_taken else "tried"


def step_record(mission: int, step: int, dt: float, phase: str, state: Tensor, pi: Tensor, action: Tensor,
                info: Mapping[str, Any], v: Solution, q: Solution | None, update: UpdateResult | None,
                mpc: ScenarioTreeMPC, solves: int, source: str, record_predictions: bool) -> StepRecord:
    """The record of step k: s_k, pi(s_k), a_k, L(s_k, a_k), the acting V solve (``v``), the
    learning step's Q solve and update (None outside the learning phase), theta^h after it."""
    nan = math.nan
    cost = info["cost"]
    return StepRecord(
        mission=mission, step=step, time=step * dt, phase=phase, state=state.tolist(),
        policy_action=pi.tolist(), action=action.tolist(), cost=cost["total"], cost_power=cost["power"],
        cost_time=cost["time"], cost_obstacle=cost["obstacle"],
        delta=nan if update is None else update.delta,
        update_applied=False if update is None else update.applied,
        update_skipped="" if update is None else update.skipped or "",
        grad_norm=nan if update is None else update.grad_norm,
        theta_h=mpc.theta.theta_h.detach().tolist(),
        v_status=v.status, v_iterations=int(v.iterations), v_time=float(v.stats.total_time),
        q_status="" if q is None else q.status, q_iterations=0 if q is None else int(q.iterations),
        q_time=0.0 if q is None else float(q.stats.total_time),
        solves=solves, policy_source=source,
        clearance=float(info["clearance"]), collision=bool(info["collision"]),
        prediction=v.states[..., :2].detach().tolist() if record_predictions else None,
        v_restart=_restart_label(v),
    )
