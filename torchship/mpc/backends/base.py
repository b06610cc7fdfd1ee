"""The backend interface and the shared part of the canonical (generic sparse) backends."""

from __future__ import annotations

import abc
import time
from typing import NamedTuple

import numpy as np


class CanonicalSolution(NamedTuple):
    """A canonical solver's primal-dual point: x [n], y [n_eq] of A x = b, z [n_ineq] >= 0 of
    G x <= h, z_lo / z_hi [n] >= 0 of the variable bounds (0 where a bound is infinite)."""

    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    z_lo: np.ndarray
    z_hi: np.ndarray
    status: str  # "solved" or the solver's own status name
    iterations: int


class QPBackend(abc.ABC):
    """Solves the QP of one :class:`~torchship.mpc.subproblem.QPSubproblem`.

    Args:
        sub: the subproblem (its layout, bounds and, for canonical backends, its data map).
        max_iter: the solver's iteration limit.
    """

    name: str = "?"
    #: ``solve`` takes ``guess=`` too: the SQP's linearisation point and multipliers (a warm start)
    accepts_guess: bool = False

    def __init__(self, sub, max_iter: int) -> None:
        self.sub, self.max_iter = sub, int(max_iter)

    @abc.abstractmethod
    def solve(self, values: dict[str, np.ndarray], hessian: np.ndarray | None, pos_diag: np.ndarray | None,
              tol: float):
        """The subproblem's :class:`~torchship.mpc.subproblem.QPResult` at ``values``."""

    def reset(self) -> None:
        """Drop what is kept between solves: the next solve starts afresh."""


class CanonicalBackend(QPBackend):
    """A backend that solves the canonical QP written by the subproblem's direct data map."""

    def solve(self, values, hessian, pos_diag, tol):
        data = self.sub.canonical
        data.fill(values, hessian, pos_diag)
        t0 = time.perf_counter()
        sol = self.solve_canonical(tol)
        return self.sub.result(sol, time.perf_counter() - t0)

    @abc.abstractmethod
    def solve_canonical(self, tol: float) -> CanonicalSolution:
        """Solve the QP now in ``self.sub.canonical`` to tolerance ``tol``."""
