r"""The convex SCP subproblem of the scenario-tree MPC, written once in cvxpy (paper eq. MPC).

Around a guess (x̄, ū) the SCP replaces eq. con-e by its linearisation and eq. con-si1i /
con-si2i by the linearisation of the concave h (an inner approximation), giving the QP

.. math::

    \min_{X, U, S}\ \sum W \odot X^2 + q_x^\top X + \sum W_u \odot U^2 + q_u^\top U
        + \sum_k \|L_k x_{k,N}\|^2 + \omega^\top S \\
    \text{s.t.}\ x_{k,i+1} = A_{k,i} x_{k,i} + B_{k,i} u_{n(k,i)} + c_{k,i},\quad
    x_{k,0} = s,\quad G_j p_{k,i} + g_{k,i,j} \le S_{k,i,j},\quad S \ge 0,\quad
    a_{min} \le U \le a_{max}\ [,\ u_0 = a]

over the input *nodes* U of the tree (non-anticipativity by construction).  Every number is a
cvxpy Parameter and the problem is DPP (``is_dcp(dpp=True)``): it is canonicalised once; each
solve maps the stacked parameter vector to solver data with cvxpy's one sparse product
(``ParamConeProg.apply_parameters``, as cvxpylayers does) and calls the solver directly,
re-using its symbolic factorisation (fixed sparsity, ``keep_zeros``).  cvxpy's ``solve()`` is
never called on the hot path.

Weights of the quadratic terms are written as ``multiply(W, square(X))`` rather than
``multiply(W, square(X - X_ref))``: the latter multiplies two parameter-dependent terms and is
not DPP (a ~30x slower re-canonicalisation per solve).

Duals are returned in the sign convention of the Lagrangian
f + lambda^T (x_{+} - A x - B u - c) + nu^T (x_0 - s) + mu^T (G p + g - S) - zeta^T S
+ z_hi^T (U - a_max) + z_lo^T (a_min - U) [+ eta^T (u_0 - a)], with mu, zeta, z >= 0.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import cvxpy as cp
import numpy as np
import scipy.sparse as sp

from torchship.mpc.tree import ScenarioTree

__all__ = ["ConvexSubproblem", "QPResult", "SOLVERS"]

SOLVERS = ("piqp", "clarabel")


@dataclass
class QPResult:
    """Primal-dual solution of one subproblem (numpy, layouts as in :class:`ConvexSubproblem`)."""

    X: np.ndarray  # [M*(N+1), 6]
    U: np.ndarray  # [num_nodes, 3]
    S: np.ndarray  # [M*(N+1), N_o]
    lam_dyn: np.ndarray  # [M*N, 6]
    lam_x0: np.ndarray  # [M, 6]
    lam_a: np.ndarray | None  # [3]
    mu_obs: np.ndarray  # [M*(N+1), N_o]
    zeta: np.ndarray  # [M*(N+1), N_o]  slack bound duals
    z_lo: np.ndarray  # [num_nodes, 3]
    z_hi: np.ndarray  # [num_nodes, 3]
    status: str
    iterations: int
    solve_time: float
    info: dict = field(default_factory=dict)


class ConvexSubproblem:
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
        solver: ``"piqp"`` (sparse proximal interior point, default) or ``"clarabel"``.
        tol: solver tolerance (absolute and relative).
        max_iter: solver iteration limit.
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
        #: rows of X: scenario k, stage i -> k*(N+1) + i
        self.prev = np.array([k * (N + 1) + i for k in range(M) for i in range(N)])
        self.next = self.prev + 1
        self.first = np.arange(M) * (N + 1)
        self.terminal = self.first + N
        #: input node of each dynamics row (k, i)
        self.node_of_row = tree.node_index.reshape(-1)
        #: [num_nodes, M*N] sparse: sums per-row quantities onto the input nodes that share them
        self.node_sum = sp.csr_matrix(
            (np.ones(nd), (self.node_of_row, np.arange(nd))), shape=(tree.num_nodes, nd)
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
        Xp, Up = X[self.prev, :], U[self.node_of_row, :]
        dyn = []
        for r in range(6):
            rhs = sum(cp.multiply(P["A"][:, 6 * r + j], Xp[:, j]) for j in range(6))
            rhs = rhs + sum(cp.multiply(P["B"][:, 3 * r + j], Up[:, j]) for j in range(3))
            dyn.append(X[self.next, r] - rhs - P["c"][:, r] == 0)
        x0 = X[self.first, :] - np.ones((M, 1)) @ cp.reshape(P["x0"], (1, 6), order="C") == 0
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
            + sum(cp.sum_squares(P["Lt"][6 * k : 6 * k + 6, :] @ X[self.terminal[k], :]) for k in range(M))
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
        self._solver_obj = None

    def _build_data_maps(self) -> None:
        """Positions of every solver-data entry in cvxpy's flat problem-data vector.

        cvxpy maps the stacked parameter vector to all problem data with one sparse product
        (``reduced_mat @ param_vec``); ``apply_parameters`` then builds and slices scipy
        matrices on every call (~2.5 ms here).  Running that slicing once on a probe vector
        (entry ids as values) tells where each entry lands, so a solve is one product and a
        few gathers into fixed CSC patterns -- cvxpylayers' idea, taken to the solver's layout.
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
        cols9 = np.concatenate((self._xcol[self.prev], self._ucol[self.node_of_row]), axis=1)  # [nd, 9]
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

    def reset(self) -> None:
        """Drop the solver object: the next solve sets it up afresh."""
        self._solver_obj = None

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
    ) -> QPResult:
        """Solve with parameter ``values`` (name -> array of the parameter's shape).

        ``tol`` (>= the structure's tolerance) loosens this one solve: an SQP iterate far
        from the solution gains nothing from a QP solved to 1e-9.

        ``hessian`` [M*N, 9, 9]: curvature blocks on (x_{k,i}, u_{k,i}) and ``pos_diag``
        [M*(N+1), 2]: a diagonal on every state row's (x, y), both added to the cost as
        0.5 z^T H z (the linear terms that centre them are the caller's, in ``qx``/``qu``).
        """
        P_data, q, A, b, F, g = self._problem_data(values)
        Pm = self._assemble_P(P_data, hessian, pos_diag)
        lb, ub = self._lb, self._ub
        tol = self.tol if tol is None else max(float(tol), self.tol)
        t0 = time.perf_counter()
        if self.solver == "piqp":
            x, y, zu, zb_lo, zb_hi, status, iters = self._solve_piqp(Pm, q, A, b, F, g, lb, ub, tol)
        else:
            x, y, zu, zb_lo, zb_hi, status, iters = self._solve_clarabel(Pm, q, A, b, F, g, lb, ub, tol)
        elapsed = time.perf_counter() - t0
        zb_lo = np.nan_to_num(zb_lo, nan=0.0, posinf=0.0, neginf=0.0)
        zb_hi = np.nan_to_num(zb_hi, nan=0.0, posinf=0.0, neginf=0.0)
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
            status=status,
            iterations=iters,
            solve_time=elapsed,
        )

    def _solve_piqp(self, Pm, q, A, b, F, g, lb, ub, tol):
        import piqp

        solver = self._solver_obj
        if solver is None:
            solver = piqp.SparseSolver()
            s = solver.settings
            # the duality gap too: an interior input 1e-2 from its bound kept a 1e-5 multiplier
            s.check_duality_gap = True
            s.max_iter = self.max_iter
            s.verbose = False
            solver.setup(P=Pm, c=q, A=A, b=b, G=F, h_u=g, x_l=lb, x_u=ub)
            self._solver_obj = solver
        else:
            solver.update(P=Pm, c=q, A=A, b=b, G=F, h_u=g, x_l=lb, x_u=ub)
        s = solver.settings
        s.eps_abs = s.eps_rel = s.eps_duality_gap_abs = s.eps_duality_gap_rel = tol
        status = solver.solve()
        r = solver.result
        name = getattr(status, "name", str(status))
        ok = "solved" if name == "PIQP_SOLVED" else name
        zu = np.asarray(r.z_u) if hasattr(r, "z_u") else np.asarray(r.z)
        return (np.asarray(r.x), np.asarray(r.y), zu, np.asarray(r.z_bl), np.asarray(r.z_bu), ok, int(r.info.iter))

    def _solve_clarabel(self, Pm, q, A, b, F, g, lb, ub, tol):
        import clarabel

        n = self.n_var
        eye = sp.identity(n, format="csc")
        lo_idx = np.flatnonzero(np.isfinite(lb)) if lb is not None else np.zeros(0, int)
        hi_idx = np.flatnonzero(np.isfinite(ub)) if ub is not None else np.zeros(0, int)
        Acl = sp.vstack([A, F, -eye[lo_idx], eye[hi_idx]], format="csc")
        bcl = np.concatenate([b, g, -lb[lo_idx] if lb is not None else [], ub[hi_idx] if ub is not None else []])
        cones = [clarabel.ZeroConeT(A.shape[0]), clarabel.NonnegativeConeT(F.shape[0] + len(lo_idx) + len(hi_idx))]
        s = clarabel.DefaultSettings()
        s.verbose = False
        s.tol_gap_abs = s.tol_gap_rel = s.tol_feas = s.tol_ktratio = tol
        s.max_iter = self.max_iter
        solver = clarabel.DefaultSolver(Pm, q, Acl, bcl, cones, s)
        sol = solver.solve()
        z = np.asarray(sol.z)
        m0, m1 = A.shape[0], A.shape[0] + F.shape[0]
        zb_lo, zb_hi = np.zeros(n), np.zeros(n)
        zb_lo[lo_idx] = z[m1 : m1 + len(lo_idx)]
        zb_hi[hi_idx] = z[m1 + len(lo_idx) :]
        status = str(sol.status)
        ok = "solved" if status == "Solved" else status
        return np.asarray(sol.x), z[:m0], z[m0:m1], zb_lo, zb_hi, ok, int(sol.iterations)
