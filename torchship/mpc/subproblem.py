r"""The QP subproblem of the scenario-tree MPC, written once in cvxpy (paper eq. MPC).

Around a guess (x̄, ū) the SQP replaces eq. con-e by its linearisation and eq. con-si1i /
con-si2i by the linearisation of the concave h (an inner approximation), giving the QP

.. math::

    \min_{X, U, S}\ \sum W \odot X^2 + q_x^\top X + \sum W_u \odot U^2 + q_u^\top U
        + \sum_k \|L_k x_{k,N}\|^2 + \omega^\top S \\
    \text{s.t.}\ x_{k,i+1} = A_{k,i} x_{k,i} + B_{k,i} u_{n(k,i)} + c_{k,i},\quad
    x_{k,0} = s,\quad G_j p_{k,i} + g_{k,i,j} \le S_{k,i,j},\quad S \ge 0,\quad
    a_{min} \le U \le a_{max}\ [,\ u_0 = a]

over the input *nodes* U of the tree (non-anticipativity by construction).  Every number is a
cvxpy Parameter and the problem is DPP (``is_dcp(dpp=True)``): it is canonicalised once, and the
cvxpy problem is the one definition of the QP.  Its canonical data are affine in the parameters,

.. math::

    \mathrm{vec}(P, q, A, b, G, h) = T\, [\,v;\ \mathrm{vec}\,H;\ \mathrm{vec}\,D;\ 1\,],

with v the parameter values, H the curvature blocks and D the position diagonal (which cvxpy
cannot express in DPP form, see :meth:`QPSubproblem._build_hessian_pattern`).  At
construction :class:`CanonicalData` reads T off cvxpy's own maps (``reduced_mat`` of A and P,
``q``, the slicing of ``apply_parameters``), composed once with the permutation from the
parameters' C-order values to cvxpy's Fortran-order parameter vector and the scatter of H and D
into P's fixed upper-triangular pattern.  A solve copies the values into one vector and runs
one compiled sparse product into the solver's fixed data arrays: no cvxpy call, no parameter
vector, no scipy matrix is built.  The solver (:mod:`torchship.mpc.backends`) re-uses its
symbolic factorisation (fixed sparsity).  cvxpy's ``solve()`` is never called on the hot path.

Weights of the quadratic terms are written as ``multiply(W, square(X))`` rather than
``multiply(W, square(X - X_ref))``: the latter multiplies two parameter-dependent terms and is
not DPP (a ~30x slower re-canonicalisation per solve).

Duals are returned in the sign convention of the Lagrangian
f + lambda^T (x_{+} - A x - B u - c) + nu^T (x_0 - s) + mu^T (G p + g - S) - zeta^T S
+ z_hi^T (U - a_max) + z_lo^T (a_min - U) [+ eta^T (u_0 - a)], with mu, zeta, z >= 0.
"""

from __future__ import annotations

import copy as _copy
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import cvxpy as cp
import numpy as np
import scipy.sparse as sp
from numba import njit

from torchship.mpc.backends import BACKENDS, make_backend
from torchship.mpc.tree import ScenarioTree

__all__ = ["CanonicalData", "Multipliers", "QPSubproblem", "QPResult", "SOLVERS"]

SOLVERS = tuple(BACKENDS)  # ("piqp", "clarabel", "riccati")


@dataclass
class Multipliers:
    """The multipliers of the NLP (and of its QPs) in the row layout, numpy, with the sign
    convention of the module docstring; ``Solution.duals`` names them
    (:data:`torchship.mpc.solution.DUAL_NAMES`)."""

    lam_dyn: np.ndarray  # [M*N, 6] the dynamics
    lam_x0: np.ndarray  # [M, 6] x_{k,0} = s
    lam_a: np.ndarray | None  # [3] u_0 = a (None: the V problem)
    mu_obs: np.ndarray  # [M*(N+1), N_o] the obstacles
    zeta: np.ndarray  # [M*(N+1), N_o] slack bound duals
    z_lo: np.ndarray  # [num_nodes, 3]
    z_hi: np.ndarray  # [num_nodes, 3]

    def arrays(self) -> tuple[np.ndarray | None, ...]:
        """Every multiplier, in field order."""
        return (self.lam_dyn, self.lam_x0, self.lam_a, self.mu_obs, self.zeta, self.z_lo, self.z_hi)

@dataclass
class QPResult(Multipliers):
    """Primal-dual solution of one subproblem (numpy, layouts as in :class:`QPSubproblem`)."""

    X: np.ndarray  # [M*(N+1), 6]
    U: np.ndarray  # [num_nodes, 3]
    S: np.ndarray  # [M*(N+1), N_o]
    status: str
    iterations: int
    solve_time: float
    info: dict = field(default_factory=dict)


_COMPILED: dict[tuple, QPSubproblem] = {}  # the process's compiled subproblems, by structure


class QPSubproblem:
    """One compiled QP structure: a tree, N_o obstacles, input bounds, with/without u_0 = a.

    Args:
        tree: the scenario tree.
        num_obstacles: N_o.
        a_min, a_max: input bounds [3].
        fix_first_input: add u_0 = a (the Q-function problem); u_0's bounds are then dropped
            (a is checked against them) so that no bound is active together with u_0 = a.
        dead_inputs: [num_nodes, 3] bool, inputs that no scenario of their node can use (a
            failed thruster after the branching): fixed to 0 by an equality instead of sitting
            on the bound 0 with a zero multiplier -- a degenerate, weakly active bound on which
            the interior-point solver stalls at sqrt(tol).
        solver: a backend of :data:`~torchship.mpc.backends.BACKENDS`: ``"piqp"`` (sparse
            proximal interior point, default), ``"clarabel"`` or ``"riccati"`` (the structured
            interior point, :mod:`torchship.mpc.backends.riccati`).
        tol: solver tolerance (absolute and relative).
        max_iter: solver iteration limit.
        backend_options: keyword options of the backend (the Riccati backend's ``settings``).
    """

    def __init__(
        self,
        tree: ScenarioTree,
        num_obstacles: int,
        a_min: np.ndarray,
        a_max: np.ndarray,
        fix_first_input: bool = False,
        dead_inputs: np.ndarray | None = None,
        solver: str = "piqp",
        tol: float = 1e-9,
        max_iter: int = 200,
        backend_options: Mapping[str, Any] | None = None,
    ) -> None:
        if solver not in SOLVERS:
            raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")
        if not 0 < tol < 1e-2:
            raise ValueError(f"tol must be in (0, 1e-2), got {tol}")
        self.tree, self.solver, self.tol, self.max_iter = tree, solver, float(tol), int(max_iter)
        M, N, No = tree.num_scenarios, tree.horizon, num_obstacles
        self.M, self.N, self.No = M, N, No
        nx, nd, nn = M * (N + 1), M * N, tree.num_nodes
        self.nx, self.nd, self.nn = nx, nd, nn
        #: the tree's row layout (the NLP's): state rows k(N+1) + i, dynamics rows kN + i
        self.rows = tree.row_layout()
        #: [num_nodes, M*N] sparse: sums per-row quantities onto the input nodes that share them
        self.node_sum = sp.csr_matrix(
            (np.ones(nd), (self.rows.node_of_step, np.arange(nd))), shape=(tree.num_nodes, nd)
        )

        dead = np.zeros((nn, 3), dtype=bool) if dead_inputs is None else np.asarray(dead_inputs, dtype=bool)
        if dead.shape != (nn, 3):
            raise ValueError(f"dead_inputs must have shape {(nn, 3)}, got {dead.shape}")
        lb = np.array(np.broadcast_to(a_min, (nn, 3)), dtype=float)
        ub = np.array(np.broadcast_to(a_max, (nn, 3)), dtype=float)
        free_bounds = dead.copy()
        if fix_first_input:
            free_bounds[0] = True
        lb[free_bounds], ub[free_bounds] = -np.inf, np.inf
        self.dead = dead  #: [num_nodes, 3] inputs held at 0 (no scenario of the node uses them)
        self.a_min, self.a_max, self.fix_first_input = a_min, a_max, bool(fix_first_input)
        X = cp.Variable((nx, 6), name="X")
        U = cp.Variable((nn, 3), name="U", bounds=[lb, ub])
        S = cp.Variable((nx, No), name="S", nonneg=True) if No else None
        P = {
            "A": cp.Parameter((nd, 36), name="A"),
            "B": cp.Parameter((nd, 18), name="B"),
            "c": cp.Parameter((nd, 6), name="c"),
            "W": cp.Parameter((nx, 6), name="W", nonneg=True),
            "qx": cp.Parameter((nx, 6), name="qx"),
            "Wu": cp.Parameter((nn, 3), name="Wu", nonneg=True),
            "qu": cp.Parameter((nn, 3), name="qu"),
            "Lt": cp.Parameter((M * 6, 6), name="Lt"),
            "x0": cp.Parameter(6, name="x0"),
        }
        if No:
            P["G"] = cp.Parameter((No * nx, 2), name="G")
            P["g"] = cp.Parameter((nx, No), name="g")
            P["omega"] = cp.Parameter((nx, No), name="omega", nonneg=True)
        Xp, Up = X[self.rows.prev, :], U[self.rows.node_of_step, :]
        dyn = []
        for r in range(6):
            rhs = sum(cp.multiply(P["A"][:, 6 * r + j], Xp[:, j]) for j in range(6))
            rhs = rhs + sum(cp.multiply(P["B"][:, 3 * r + j], Up[:, j]) for j in range(3))
            dyn.append(X[self.rows.next, r] - rhs - P["c"][:, r] == 0)
        x0 = X[self.rows.first, :] - np.ones((M, 1)) @ cp.reshape(P["x0"], (1, 6), order="C") == 0
        obs = []
        for j in range(No):
            Gj = P["G"][j * nx : (j + 1) * nx, :]
            obs.append(cp.multiply(Gj[:, 0], X[:, 0]) + cp.multiply(Gj[:, 1], X[:, 1]) + P["g"][:, j] <= S[:, j])
        cons = dyn + [x0] + obs
        for j in range(3):
            rows = np.flatnonzero(dead[:, j])
            if rows.size:
                cons.append(U[rows, j] == 0)
        fix = None
        if fix_first_input:
            P["a"] = cp.Parameter(3, name="a")
            fix = U[0, :] - P["a"] == 0
            cons.append(fix)
        cost = (
            cp.sum(cp.multiply(P["W"], cp.square(X)))
            + cp.sum(cp.multiply(P["qx"], X))
            + cp.sum(cp.multiply(P["Wu"], cp.square(U)))
            + cp.sum(cp.multiply(P["qu"], U))
            + sum(cp.sum_squares(P["Lt"][6 * k : 6 * k + 6, :] @ X[self.rows.terminal[k], :]) for k in range(M))
        )
        if No:
            cost = cost + cp.sum(cp.multiply(P["omega"], S))
        problem = cp.Problem(cp.Minimize(cost), cons)
        if not problem.is_dcp(dpp=True):  # pragma: no cover - a structural bug, not user input
            raise RuntimeError("the MPC subproblem must be DPP")
        self.params, self.problem = P, problem
        self.variables = {"X": X, "U": U, "S": S}
        self._fill_defaults()
        t0 = time.perf_counter()
        data, _, _ = problem.get_problem_data(cp.PIQP, enforce_dpp=True)
        self.compile_time = time.perf_counter() - t0
        self._prog = data[cp.settings.PARAM_PROB]
        self.n_eq, self.n_ineq, self.n_var = data["n_eq"], data["n_ineq"], data["n_var"]
        col = self._prog.var_id_to_col
        self._xcol = col[X.id] + np.arange(nx * 6).reshape(6, nx).T  # Fortran order
        self._ucol = col[U.id] + np.arange(nn * 3).reshape(3, nn).T
        self._scol = col[S.id] + np.arange(nx * No).reshape(No, nx).T if No else np.zeros((nx, 0), int)
        rows = self._constraint_rows()
        self._dyn_rows = np.stack([rows[c.id] for c in dyn], axis=1)  # [nd, 6], eq rows
        self._x0_rows = rows[x0.id].reshape(6, M).T  # [M, 6] (Fortran order of [M, 6])
        self._obs_rows = np.stack([rows[c.id] for c in obs], axis=1) if No else np.zeros((nx, 0), int)
        self._fix_rows = rows[fix.id] if fix is not None else None
        self._build_data_maps()
        self._build_hessian_pattern()
        #: the direct map to the canonical QP data, which the generic backends read
        self.canonical = CanonicalData(self)
        self.backend_name = solver
        self.backend_options = dict(backend_options or {})
        self.backend = make_backend(solver, self, self.max_iter, **self.backend_options)

    def _build_data_maps(self) -> None:
        """Positions of every solver-data entry in cvxpy's flat problem-data vector.

        cvxpy maps the stacked parameter vector to all problem data with one sparse product
        (``reduced_mat @ param_vec``); ``apply_parameters`` then builds and slices scipy
        matrices on every call (~2.5 ms here).  Running that slicing once on a probe vector
        (entry ids as values) tells where each entry lands in fixed CSC patterns --
        cvxpylayers' idea, taken to the solver's layout.  These positions define the reference
        path (:meth:`reference_data`) and, composed with cvxpy's products, the direct map of
        :class:`CanonicalData`.
        """
        prog = self._prog
        prog.reduced_A.cache(keep_zeros=True)
        prog.reduced_P.cache(keep_zeros=True)
        indices, indptr, shape = prog.reduced_A.problem_data_index
        nnz = prog.reduced_A.reduced_mat.shape[0]
        probe = sp.csc_matrix((np.arange(1, nnz + 1, dtype=float), indices, indptr), shape=shape)
        AF, bg = probe[:, :-1].tocsc(), probe[:, -1].toarray().ravel()
        A, F = AF[: self.n_eq].tocsc(), AF[self.n_eq :].tocsc()
        A.sort_indices()
        F.sort_indices()
        self._A_pat = (A.indices.copy(), A.indptr.copy(), A.shape)
        self._F_pat = (F.indices.copy(), F.indptr.copy(), F.shape)
        self._A_src = A.data.astype(np.int64) - 1
        self._F_src = F.data.astype(np.int64) - 1
        self._bg_src = bg.astype(np.int64) - 1  # -1: structurally zero
        self._lb = prog.lower_bounds if prog.lower_bounds is not None else np.full(self.n_var, -np.inf)
        self._ub = prog.upper_bounds if prog.upper_bounds is not None else np.full(self.n_var, np.inf)

    # The reference path: cvxpy's own product per solve (what CanonicalData replaces; the tests
    # hold the two equal).
    def _param_vector(self, values: dict[str, np.ndarray]) -> np.ndarray:
        prog = self._prog
        vec = np.zeros(prog.total_param_size + 1)
        for name, value in values.items():
            p = self.params[name]
            col = prog.param_id_to_col[p.id]
            vec[col : col + p.size] = np.asarray(value, dtype=float).reshape(-1, order="F")
        vec[-1] = 1.0  # the constant column
        return vec

    def _problem_data(self, values: dict[str, np.ndarray]):
        """(P data in cvxpy's order, q, A, b, F, g) with one sparse product per block."""
        prog = self._prog
        vec = self._param_vector(values)
        flat = prog.reduced_A.reduced_mat @ vec
        bg = np.where(self._bg_src >= 0, flat[np.maximum(self._bg_src, 0)], 0.0)
        A = sp.csc_matrix((flat[self._A_src], *self._A_pat[:2]), shape=self._A_pat[2])
        F = sp.csc_matrix((-flat[self._F_src], *self._F_pat[:2]), shape=self._F_pat[2])
        q = (prog.q @ vec)[:-1]
        P_data = prog.reduced_P.reduced_mat @ vec
        return P_data, np.asarray(q).ravel(), A, -bg[: self.n_eq], F, bg[self.n_eq :]

    def _build_hessian_pattern(self) -> None:
        """Upper-triangular pattern of P = P_cvxpy + Lagrangian Hessian blocks, fixed forever.

        cvxpy cannot take a parametric dense 9x9 block per stage in DPP form without an
        auxiliary variable per entry (quad_form with a Parameter matrix is not DPP), so the
        SQP curvature of the dynamics is scattered into the solver's P directly, at positions
        computed once here.  The solver then sees one fixed sparsity pattern.
        """
        indices, indptr, shape = self._prog.reduced_P.problem_data_index
        nnzP = self._prog.reduced_P.reduced_mat.shape[0]
        P0 = sp.csc_matrix((np.ones(nnzP), indices, indptr), shape=shape).tocoo()  # cvxpy's data order
        cols9 = np.concatenate((self._xcol[self.rows.prev], self._ucol[self.rows.node_of_step]), axis=1)  # [nd, 9]
        rb = np.repeat(cols9[:, :, None], 9, axis=2).ravel()
        cb = np.repeat(cols9[:, None, :], 9, axis=1).ravel()
        # and the (x, y) diagonal of every state row, for the obstacles' curvature
        rd = self._xcol[:, :2].ravel()
        rb, cb = np.concatenate((rb, rd)), np.concatenate((cb, rd))
        self._n_block = cols9.shape[0] * 81
        n = self.n_var
        r = np.concatenate((P0.row, rb))
        c = np.concatenate((P0.col, cb))
        keep = r <= c
        keys = c[keep].astype(np.int64) * n + r[keep]
        uniq, inverse = np.unique(keys, return_inverse=True)
        pos = np.full(len(r), -1, dtype=np.int64)
        pos[keep] = inverse
        self._P_nnz0 = P0.nnz
        self._P_pos0, self._P_posb = pos[: P0.nnz], pos[P0.nnz :]
        self._P_keep0, self._P_keepb = keep[: P0.nnz], keep[P0.nnz :]
        self._P_indices = (uniq % n).astype(np.int32)
        counts = np.bincount((uniq // n).astype(np.int64), minlength=n)
        self._P_indptr = np.concatenate(([0], np.cumsum(counts))).astype(np.int32)
        self._P_size = len(uniq)

    def _assemble_P(self, P_data: np.ndarray, hess: np.ndarray | None, pos_diag: np.ndarray | None) -> sp.csc_matrix:
        data = np.bincount(self._P_pos0[self._P_keep0], weights=P_data[self._P_keep0], minlength=self._P_size)
        if hess is not None or pos_diag is not None:
            extra = np.concatenate((
                np.zeros(self._n_block) if hess is None else hess.ravel(),
                np.zeros(self.nx * 2) if pos_diag is None else pos_diag.ravel(),
            ))
            data += np.bincount(self._P_posb[self._P_keepb], weights=extra[self._P_keepb], minlength=self._P_size)
        return sp.csc_matrix((data, self._P_indices, self._P_indptr), shape=(self.n_var, self.n_var))

    def reference_data(
        self, values: dict[str, np.ndarray], hessian: np.ndarray | None = None, pos_diag: np.ndarray | None = None
    ) -> tuple[sp.csc_matrix, np.ndarray, sp.csc_matrix, np.ndarray, sp.csc_matrix, np.ndarray]:
        """(P upper, q, A, b, G, h) through cvxpy's parameter vector and sparse product: the
        reference of :class:`CanonicalData` (same patterns), not used on the hot path."""
        P_data, q, A, b, F, g = self._problem_data(values)
        return self._assemble_P(P_data, hessian, pos_diag), q, A, b, F, g

    @classmethod
    def shared(cls, tree: ScenarioTree, num_obstacles: int, a_min: np.ndarray, a_max: np.ndarray,
               fix_first_input: bool, dead_inputs: np.ndarray, solver: str, tol: float,
               backend_options: Mapping[str, Any] | None = None) -> QPSubproblem:
        """A :meth:`copy` (with ``backend_options``) of the process's one compiled subproblem of
        this structure: every MPC copy of a run (evaluation missions, the terminal controller)
        would otherwise compile the same cvxpy problem again."""
        key = (solver, tree.node_index.tobytes(), tree.node_index.shape, num_obstacles, a_min.tobytes(),
               a_max.tobytes(), dead_inputs.tobytes(), bool(fix_first_input), tol)
        if key not in _COMPILED:
            _COMPILED[key] = cls(tree, num_obstacles, a_min, a_max, fix_first_input=fix_first_input,
                                 dead_inputs=dead_inputs, solver=solver, tol=tol)
        return _COMPILED[key].copy(backend_options)

    def reset(self) -> None:
        """Drop the solver's state: the next solve sets it up afresh."""
        self.backend.reset()

    def copy(self, backend_options: Mapping[str, Any] | None = None) -> QPSubproblem:
        """A subproblem of the same structure with its own data buffers and a fresh solver
        (with ``backend_options`` if given, else this one's): the compiled structure (cvxpy's
        canonicalisation, the data maps; read-only after construction) is shared, so a copy
        costs ~0.1 ms against ~0.2 s of compiling."""
        new = _copy.copy(self)
        new.canonical = self.canonical.copy()
        if backend_options is not None:
            new.backend_options = dict(backend_options)
        new.backend = make_backend(new.backend_name, new, new.max_iter, **new.backend_options)
        return new

    def _fill_defaults(self) -> None:
        # get_problem_data needs values; any with the right signs will do.
        for p in self.params.values():
            p.value = np.zeros(p.shape)
        self.params["A"].value = np.tile(np.eye(6).ravel(), (self.nd, 1))
        self.params["Wu"].value = np.ones(self.params["Wu"].shape)
        self.params["W"].value = np.ones(self.params["W"].shape)

    def _constraint_rows(self) -> dict[int, np.ndarray]:
        """Row indices (eq rows 0.., ineq rows 0..) of every canonical constraint, by id."""
        rows: dict[int, np.ndarray] = {}
        eq = ineq = 0
        for c in self._prog.constraints:
            if type(c).__name__ == "Zero":
                rows[c.id] = np.arange(eq, eq + c.size)
                eq += c.size
            else:
                rows[c.id] = np.arange(ineq, ineq + c.size)
                ineq += c.size
        return rows

    # ------------------------------------------------------------------ solve
    def solve(
        self,
        values: dict[str, np.ndarray],
        hessian: np.ndarray | None = None,
        pos_diag: np.ndarray | None = None,
        tol: float | None = None,
        guess: tuple | None = None,
    ) -> QPResult:
        """Solve with parameter ``values`` (name -> array of the parameter's shape).

        ``tol`` (>= the structure's tolerance) loosens this one solve: an SQP iterate far
        from the solution gains nothing from a QP solved to 1e-9.

        ``hessian`` [M*N, 9, 9]: curvature blocks on (x_{k,i}, u_{k,i}) and ``pos_diag``
        [M*(N+1), 2]: a diagonal on every state row's (x, y), both added to the cost as
        0.5 z^T H z (the linear terms that centre them are the caller's, in ``qx``/``qu``).

        ``guess``: a starting point for a backend that :attr:`accepts_guess` (the SQP's
        linearisation point and multipliers, see the Riccati backend); ignored otherwise.
        """
        tol = self.tol if tol is None else max(float(tol), self.tol)
        t0 = time.perf_counter()
        try:
            if guess is not None and self.backend.accepts_guess:
                return self.backend.solve(values, hessian, pos_diag, tol, guess=guess)
            return self.backend.solve(values, hessian, pos_diag, tol)
        except (ArithmeticError, ValueError, RuntimeError, np.linalg.LinAlgError) as err:
            # a solver's internal error is one failed QP, reported by its status like the
            # solver's own failures: the SQP then retries, falls back or reports the solve failed
            return self.failed(f"error:{type(err).__name__}", time.perf_counter() - t0)

    def failed(self, status: str, solve_time: float = 0.0) -> QPResult:
        """A QPResult with status ``status`` and NaN everywhere: a QP that has no solution."""
        M, N, No, nn = self.M, self.N, self.No, self.nn
        nan = lambda *shape: np.full(shape, np.nan)  # noqa: E731
        return QPResult(
            X=nan(M * (N + 1), 6), U=nan(nn, 3), S=nan(M * (N + 1), No), lam_dyn=nan(M * N, 6),
            lam_x0=nan(M, 6), lam_a=nan(3) if self.fix_first_input else None, mu_obs=nan(M * (N + 1), No),
            zeta=nan(M * (N + 1), No), z_lo=nan(nn, 3), z_hi=nan(nn, 3), status=status, iterations=0,
            solve_time=solve_time,
        )

    @property
    def accepts_guess(self) -> bool:
        """The backend starts from a guess passed to :meth:`solve`."""
        return self.backend.accepts_guess

    def result(self, sol, solve_time: float) -> QPResult:
        """The :class:`QPResult` of a canonical solution (a ``backends.CanonicalSolution``)."""
        x, y, zu = sol.x, sol.y, sol.z
        # an infinite bound's multiplier may come back inf or nan: it is 0 (np.where, not
        # nan_to_num: the latter's three passes cost ~30 us here)
        zb_lo = np.where(np.isfinite(sol.z_lo), sol.z_lo, 0.0)
        zb_hi = np.where(np.isfinite(sol.z_hi), sol.z_hi, 0.0)
        return QPResult(
            X=x[self._xcol],
            U=x[self._ucol],
            S=x[self._scol],
            lam_dyn=y[self._dyn_rows],
            lam_x0=y[self._x0_rows],
            lam_a=y[self._fix_rows] if self._fix_rows is not None else None,
            mu_obs=zu[self._obs_rows],
            zeta=zb_lo[self._scol],
            z_lo=zb_lo[self._ucol],
            z_hi=zb_hi[self._ucol],
            status=sol.status,
            iterations=sol.iterations,
            solve_time=solve_time,
        )


@njit(cache=True)
def _csr_matvec(indptr, indices, coef, x, out):
    """out = T x for T in CSR (indptr, indices, coef)."""
    for i in range(out.shape[0]):
        acc = 0.0
        for k in range(indptr[i], indptr[i + 1]):
            acc += coef[k] * x[indices[k]]
        out[i] = acc


class CanonicalData:
    r"""The direct map from a subproblem's structured arguments to its canonical QP data.

    ``fill(values, hessian, pos_diag)`` writes, in cvxpy's variable and constraint order,

    - ``P_data``: the upper-triangular P in the fixed CSC pattern (``P_indices``,
      ``P_indptr``): cvxpy's P plus the curvature blocks and the position diagonal;
    - ``q`` [n]; ``A_data`` (pattern ``A_indices``, ``A_indptr``), ``b`` [n_eq] of A x = b;
    - ``G_data`` (pattern ``G_indices``, ``G_indptr``), ``h`` [n_ineq] of G x <= h;

    all views of one buffer, overwritten by each fill.  ``x_lb``, ``x_ub`` (constant) are the
    variable bounds.  The map is the fixed sparse matrix T of the module docstring, derived
    once from cvxpy's canonicalisation; a fill is one copy of the values into the source
    vector [v; vec H; vec D; 1] (C order) and one compiled product T @ source.
    """

    def __init__(self, sub: QPSubproblem) -> None:
        prog = sub._prog
        self.n_var, self.n_eq, self.n_ineq = sub.n_var, sub.n_eq, sub.n_ineq
        self.x_lb, self.x_ub = np.asarray(sub._lb, dtype=float), np.asarray(sub._ub, dtype=float)
        # ---- the source vector: each parameter's value in C order, H, D, the constant 1
        slots, off = [], 0
        vec_to_src = np.empty(prog.total_param_size + 1, dtype=np.int64)  # cvxpy column -> source
        for name, p in sub.params.items():
            size = int(p.size)
            c_index = off + np.arange(size).reshape(p.shape)  # element -> its C-order slot
            col = prog.param_id_to_col[p.id]
            vec_to_src[col : col + size] = c_index.ravel(order="F")  # cvxpy stacks Fortran order
            slots.append((name, slice(off, off + size), size, tuple(p.shape)))
            off += size
        self._slots = tuple(slots)
        self._names = frozenset(sub.params)
        self._hess = slice(off, off + sub._n_block)
        off += sub._n_block
        self._pos = slice(off, off + 2 * sub.nx)
        off += 2 * sub.nx
        vec_to_src[-1] = off  # the constant column
        n_src = off + 1
        self._src = np.zeros(n_src)
        self._src[-1] = 1.0

        def to_src(R) -> sp.csr_matrix:
            R = sp.coo_matrix(R)
            return sp.csr_matrix((R.data, (R.row, vec_to_src[R.col])), shape=(R.shape[0], n_src))

        RA = to_src(prog.reduced_A.reduced_mat)  # rows: cvxpy's flat A-and-offset data
        RP = to_src(prog.reduced_P.reduced_mat)  # rows: cvxpy's (full, symmetric) P data
        Rq = to_src(prog.q)[: self.n_var]  # the last row is the objective's constant
        # P: cvxpy's upper-triangle entries and H, D scattered into the union pattern
        size = sub._P_size
        k0 = np.flatnonzero(sub._P_keep0)
        Q0 = sp.csr_matrix((np.ones(len(k0)), (sub._P_pos0[k0], k0)), shape=(size, RP.shape[0]))
        kb = np.flatnonzero(sub._P_keepb)
        TP = Q0 @ RP + sp.csr_matrix(
            (np.ones(len(kb)), (sub._P_posb[kb], self._hess.start + kb)), shape=(size, n_src)
        )  # kb < n_block: H; beyond: D (the slots follow each other)
        # b = -offset of the equality rows, h = offset of the inequality rows (cvxpy: A x + b in K)
        bg = sub._bg_src
        has = bg >= 0
        Tbg = sp.csr_matrix(
            (np.ones(int(has.sum())), (np.flatnonzero(has), bg[has])), shape=(len(bg), RA.shape[0])
        ) @ RA
        T = sp.vstack([TP, Rq, RA[sub._A_src], -Tbg[: self.n_eq], -RA[sub._F_src], Tbg[self.n_eq :]], format="csr")
        T.sum_duplicates()
        T.eliminate_zeros()
        T.sort_indices()
        self._T = (T.indptr.astype(np.int64), T.indices.astype(np.int64), T.data.astype(float))
        self._out = np.zeros(T.shape[0])
        self._cuts = np.cumsum([0, size, self.n_var, len(sub._A_src), self.n_eq, len(sub._F_src), self.n_ineq])
        self._view_buffer()
        self.P_indices, self.P_indptr = sub._P_indices, sub._P_indptr
        self.A_indices, self.A_indptr, self.A_shape = sub._A_pat
        self.G_indices, self.G_indptr, self.G_shape = sub._F_pat

    def _view_buffer(self) -> None:
        """P_data, q, A_data, b, G_data, h: consecutive views of the output buffer."""
        cuts = self._cuts
        self.P_data, self.q, self.A_data, self.b, self.G_data, self.h = (
            self._out[a:b] for a, b in zip(cuts[:-1], cuts[1:])
        )

    def copy(self) -> CanonicalData:
        """The same map with buffers of its own (the map's arrays are shared, read-only)."""
        new = _copy.copy(self)
        new._src, new._out = self._src.copy(), np.zeros_like(self._out)
        new._view_buffer()
        return new

    def fill(self, values: dict[str, np.ndarray], hessian: np.ndarray | None, pos_diag: np.ndarray | None) -> None:
        """Write the canonical data at ``values`` (every parameter of the subproblem, by name,
        in its shape), ``hessian`` [M*N, 9, 9] and ``pos_diag`` [M*(N+1), 2] (None: zeros)."""
        src = self._src
        if len(values) != len(self._slots) or not self._names.issuperset(values):
            raise ValueError(f"values must give exactly the parameters {sorted(self._names)}, got {sorted(values)}")
        for name, sl, size, shape in self._slots:
            v = np.asarray(values[name], dtype=float)
            if v.size != size:
                raise ValueError(f"values[{name!r}] must have shape {shape}, got {v.shape}")
            src[sl] = v.reshape(-1)
        for sl, extra in ((self._hess, hessian), (self._pos, pos_diag)):
            if extra is None:
                src[sl] = 0.0
            elif extra.size != sl.stop - sl.start:
                raise ValueError(f"hessian / pos_diag of {extra.size} entries where {sl.stop - sl.start} are needed")
            else:
                src[sl] = extra.reshape(-1)
        _csr_matvec(*self._T, src, self._out)

    def matrices(self) -> tuple[sp.csc_matrix, sp.csc_matrix, sp.csc_matrix]:
        """(P upper, A, G) as scipy CSC matrices whose data *are* this map's buffer views: built
        once by a backend, they hold the data of the latest fill."""
        n = self.n_var
        mats = (
            sp.csc_matrix((self.P_data, self.P_indices, self.P_indptr), shape=(n, n)),
            sp.csc_matrix((self.A_data, self.A_indices, self.A_indptr), shape=self.A_shape),
            sp.csc_matrix((self.G_data, self.G_indices, self.G_indptr), shape=self.G_shape),
        )
        for m, view in zip(mats, (self.P_data, self.A_data, self.G_data)):
            m.data = view  # scipy's constructor copies a view; the attribute keeps it
            # (an empty view -- no obstacles, no G rows -- shares no memory with anything)
            if view.size and not np.shares_memory(m.data, view):  # pragma: no cover - a scipy that copies
                raise RuntimeError("scipy copied the data of a canonical matrix; the backend would not see updates")
        return mats
