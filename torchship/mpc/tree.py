r"""Scenario tree of the robust MPC (paper Section "Robust Model Predictive Control", eq. non-ant).

With :math:`m_d` branches per stage up to the robust horizon :math:`N_r` there are
:math:`M = m_d^{N_r}` scenarios.  Scenario :math:`k` (0-based) realises branch
:math:`b_{k,i}`, the :math:`i`-th base-:math:`m_d` digit of :math:`k` (most significant first),
at stages :math:`i < N_r`, and keeps its last branch afterwards (the uncertainty is fixed after
the robust horizon).  The model of stage :math:`i` in scenario :math:`k` is
:math:`x_{k,i+1} = f_{b_{k,i}}(x_{k,i}, u_{k,i})`.

Non-anticipativity (eq. non-ant): :math:`u_{k,i} = u_{l,i}` when scenarios :math:`k` and
:math:`l` share the branch history before stage :math:`i`, i.e. the same state
:math:`x_{k,i} = x_{l,i}`.  Every scenario starts from :math:`s`, so stage 0 has one group;
for the paper's figure example (:math:`N = 4, m_d = 3, N_r = 2`) stage 1 has the groups
{0,1,2}, {3,4,5}, {6,7,8} and later stages are singletons.

The MPC does not write non-anticipativity as equality constraints: it gives each group one
input variable (a tree *node*), which satisfies eq. non-ant by construction and keeps the
QP subproblem smaller.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

__all__ = ["Branch", "RowLayout", "ScenarioTree"]


@dataclass(frozen=True, eq=False)
class RowLayout:
    """The solvers' row layout of a tree's trajectories: state rows k(N+1) + i hold x_{k,i}
    (scenario-major), dynamics rows kN + i the step from x_{k,i} to x_{k,i+1}."""

    scen_of_row: np.ndarray  #: [M(N+1)] scenario of each state row
    stage_of_row: np.ndarray  #: [M(N+1)] stage of each state row
    prev: np.ndarray  #: [MN] the state row a dynamics row starts from
    next: np.ndarray  #: [MN] the state row it ends at
    scen_of_step: np.ndarray  #: [MN] scenario of each dynamics row
    stage_of_step: np.ndarray  #: [MN] stage of each dynamics row
    node_of_step: np.ndarray  #: [MN] input node of each dynamics row
    first: np.ndarray  #: [M] the state rows of stage 0 (x_{k,0} = s)
    terminal: np.ndarray  #: [M] the state rows of stage N


@dataclass(frozen=True)
class Branch:
    """One realisation of the uncertainty: the vessel model with thruster ``failed`` dead.

    The paper's branches are nominal, f2 dead and f3 dead (``failed`` = None, 2, 3).
    """

    name: str
    failed: int | None = None

    def __post_init__(self) -> None:
        if self.failed is not None and (isinstance(self.failed, bool) or self.failed not in (1, 2, 3)):
            raise ValueError(f"Branch.failed must be None, 1, 2 or 3, got {self.failed!r}")


PAPER_BRANCHES = (Branch("nominal"), Branch("f2 failed", 2), Branch("f3 failed", 3))


class ScenarioTree:
    """The scenario tree: counts, branch of every (scenario, stage) and input groups.

    Args:
        branches: the branch models (or their number, giving the paper's first ``branches``);
            branch 0 is the nominal one, so scenario 0 is the nominal scenario.
        robust_horizon: N_r >= 0 stages over which the tree branches.
        horizon: N > N_r prediction stages.
    """

    def __init__(self, branches: Sequence[Branch] | int, robust_horizon: int, horizon: int) -> None:
        if isinstance(branches, int) and not isinstance(branches, bool):
            if not 1 <= branches <= len(PAPER_BRANCHES):
                raise ValueError(
                    f"branches must be 1..{len(PAPER_BRANCHES)} when given as a number, got {branches}"
                )
            branches = PAPER_BRANCHES[:branches]
        branches = tuple(branches)
        if not branches or not all(isinstance(b, Branch) for b in branches):
            raise ValueError("branches must be a non-empty sequence of Branch")
        if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
            raise ValueError(f"horizon must be an integer >= 1, got {horizon!r}")
        if (
            isinstance(robust_horizon, bool)
            or not isinstance(robust_horizon, int)
            or not 0 <= robust_horizon <= horizon
        ):
            raise ValueError(f"robust_horizon must be an integer in [0, horizon={horizon}], got {robust_horizon!r}")
        self.branches = branches
        self.robust_horizon = robust_horizon
        self.horizon = horizon
        m_d, n_r = len(branches), robust_horizon
        self.num_scenarios = m_d**n_r
        k = np.arange(self.num_scenarios)
        digits = [(k // m_d ** (n_r - 1 - i)) % m_d for i in range(n_r)] or [np.zeros_like(k)]
        last = digits[-1]
        #: branch_index[k, i]: the branch scenario k realises at stage i
        self.branch_index = np.stack(
            [digits[i] if i < n_r else last for i in range(horizon)], axis=1
        ).astype(np.int64)
        # Scenarios share the input at stage i iff they share the branches of stages < i.
        node = np.zeros((self.num_scenarios, horizon), dtype=np.int64)
        count = 0
        self._groups: list[list[list[int]]] = []
        for i in range(horizon):
            base = count
            first_seen: dict[tuple, int] = {}
            groups: list[list[int]] = []
            for s in range(self.num_scenarios):
                hist = tuple(self.branch_index[s, :i])
                if hist not in first_seen:
                    first_seen[hist] = count
                    count += 1
                    groups.append([])
                node[s, i] = first_seen[hist]
                groups[node[s, i] - base].append(s)
            self._groups.append(groups)
        #: node_index[k, i]: the input node (shared variable) of scenario k at stage i
        self.node_index = node
        self.num_nodes = count

    def input_groups(self, stage: int) -> list[list[int]]:
        """Groups of 0-based scenario indices that share the input at ``stage``."""
        if not 0 <= stage < self.horizon:
            raise ValueError(f"stage must be in [0, {self.horizon - 1}], got {stage}")
        return [list(g) for g in self._groups[stage]]

    def to_nodes(self, per_scenario: np.ndarray) -> np.ndarray:
        """Node values [num_nodes, ...] from per-scenario values [M, N, ...] (inputs, their
        multipliers); where scenarios share a node the lowest index wins (the nominal one at
        stage 0)."""
        out = np.empty((self.num_nodes, *per_scenario.shape[2:]))
        for k in reversed(range(self.num_scenarios)):
            out[self.node_index[k]] = per_scenario[k]
        return out

    def row_layout(self) -> RowLayout:
        """The row layout every solver of the MPC's NLP uses (:class:`RowLayout`)."""
        M, N = self.num_scenarios, self.horizon
        first = np.arange(M) * (N + 1)
        prev = (first[:, None] + np.arange(N)).reshape(-1)
        return RowLayout(
            scen_of_row=np.repeat(np.arange(M), N + 1), stage_of_row=np.tile(np.arange(N + 1), M),
            prev=prev, next=prev + 1, scen_of_step=np.repeat(np.arange(M), N), stage_of_step=np.tile(np.arange(N), M),
            node_of_step=self.node_index.reshape(-1), first=first, terminal=first + N,
        )

    def node_stage(self) -> np.ndarray:
        """Stage of every input node [num_nodes]."""
        stage = np.empty(self.num_nodes, dtype=np.int64)
        stage[self.node_index] = np.arange(self.horizon)[None, :]
        return stage

    def __repr__(self) -> str:
        names = ", ".join(b.name for b in self.branches)
        return (
            f"ScenarioTree(branches=[{names}], robust_horizon={self.robust_horizon}, "
            f"horizon={self.horizon}, num_scenarios={self.num_scenarios})"
        )
