"""The prediction model the MPCs solve with: :class:`ObservedModel` puts the observer of the
current (or none) behind one call per solve, and counts the mission's solves by kind.

Apart from the training loop because every solve of a mission goes through it, whichever
controller acts: the loop asks for V or Q at a plant state and a phase, and the model decides
the state and disturbance the solve predicts from.
"""

from __future__ import annotations

import contextlib
import warnings
from typing import Any

import torch
from torch import Tensor

from torchship.mpc import CurrentObserver, MPCSolveWarning, PredictionErrorObserver, ScenarioTreeMPC, Solution
from trainers import interrupt

__all__ = ["ObservedModel", "OBSERVERS"]

#: the models of the current the MPCs can predict with (``Trainer(observer=...)``)
OBSERVERS = {"current": CurrentObserver, "additive": PredictionErrorObserver}


class ObservedModel:
    """The prediction model the MPCs solve with, behind one call: ``value(mpc, s, phase)``.

    With an observer (:class:`~torchship.mpc.CurrentObserver` or
    :class:`~torchship.mpc.PredictionErrorObserver`) a solve from the plant state s is made
    from the observer's model state of s with its disturbance estimate; without one, or in the
    learning phase and the evaluation when ``observe_in_learning`` is off, from s with the
    plain model.  :meth:`observe` feeds the observer every transition of the mission, whichever
    controller acted.  The object also counts the mission's solves by kind (``"value"``,
    ``"q"``, ``"terminal"``) and the failed ones.
    """

    def __init__(self, observer: CurrentObserver | PredictionErrorObserver | None, observe_in_learning: bool) -> None:
        self.observer = observer
        self.observe_in_learning = bool(observe_in_learning)
        self.solves = {"value": 0, "q": 0, "terminal": 0}
        self.failures = 0

    @property
    def num_solves(self) -> int:
        return sum(self.solves.values())

    def model(self, state: Tensor, phase: str) -> tuple[Tensor, Tensor | None]:
        """The state a solve in ``phase`` starts from and the disturbance its model adds."""
        if self.observer is None or (phase != "terminal" and not self.observe_in_learning):
            return state, None
        return self.observer.model_state(state), self.observer.disturbance

    def value(self, mpc: ScenarioTreeMPC, state: Tensor, phase: str, warm_start: Any = "auto") -> Solution:
        """V(s) of ``mpc`` with the model of ``phase`` (a terminal solve in the terminal phase).

        ``"auto"`` is the MPC's own warm start: its previous converged solve, shifted, with its
        multipliers; cold after a failed one (docs/design.md, "The training loop").
        """
        ms, md = self.model(state, phase)
        acting = phase in ("eval", "terminal")  # acting only: no graph to theta, no KKT sensitivity
        with torch.no_grad() if acting else contextlib.nullcontext():
            return self._counted("terminal" if phase == "terminal" else "value",
                                 lambda: mpc.value(ms, warm_start, md))

    def q_value(self, mpc: ScenarioTreeMPC, state: Tensor, action: Tensor) -> Solution:
        """Q(s, a) of the learning MPC, warm from its last solve (V(s), the same model)."""
        ms, md = self.model(state, "learn")
        return self._counted("q", lambda: mpc.q_value(ms, action, "auto", md))

    def observe(self, state: Tensor, action: Tensor, next_state: Tensor) -> None:
        """One plant transition s --a--> s+ (the observer's filter update)."""
        if self.observer is not None:
            self.observer.update(state, action, next_state)

    def _counted(self, kind: str, solve: Any) -> Solution:
        with warnings.catch_warnings():  # a failed solve is counted and handled, not a warning
            warnings.simplefilter("ignore", MPCSolveWarning)
            sol = solve()
        self.solves[kind] += 1
        self.failures += not sol.ok
        interrupt.check()  # a Ctrl-C that was swallowed inside the solve stops the run here
        return sol
