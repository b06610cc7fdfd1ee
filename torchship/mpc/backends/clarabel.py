r"""Clarabel (interior point for conic programs) on the canonical QP.

Clarabel takes one constraint matrix and a list of cones, so the QP becomes

.. math::

    \begin{bmatrix} A \\ G \\ -I_{lo} \\ I_{hi} \end{bmatrix} x + s =
    \begin{bmatrix} b \\ h \\ -x_l \\ x_u \end{bmatrix},\quad
    s \in \{0\}^{n_{eq}} \times \mathbb{R}_+^{n_{ineq} + n_{lo} + n_{hi}}

with the rows of the finite bounds only.  Its pattern is fixed: the stacked matrix is built
once and each solve writes A's and G's data into it by one gather.  The solver is constructed
afresh per solve (no warm start, as before).
"""

from __future__ import annotations

import clarabel
import numpy as np
import scipy.sparse as sp

from torchship.mpc.backends.base import CanonicalBackend, CanonicalSolution


class ClarabelBackend(CanonicalBackend):
    name = "clarabel"

    def __init__(self, sub, max_iter: int) -> None:
        super().__init__(sub, max_iter)
        d = sub.canonical
        n = d.n_var
        lb, ub = d.x_lb, d.x_ub
        self._lo, self._hi = np.flatnonzero(np.isfinite(lb)), np.flatnonzero(np.isfinite(ub))
        # probe: A's and G's data positions as 1-based ids, the bound rows' entries as -1
        nA, nG = len(d.A_data), len(d.G_data)
        P, A, G = d.matrices()
        eye = sp.identity(n, format="csc")
        probe = sp.vstack([
            sp.csc_matrix((np.arange(1, nA + 1, dtype=float), A.indices, A.indptr), shape=A.shape),
            sp.csc_matrix((np.arange(nA + 1, nA + nG + 1, dtype=float), G.indices, G.indptr), shape=G.shape),
            -eye[self._lo], -eye[self._hi],
        ], format="csc")
        probe.sort_indices()
        ids = np.rint(probe.data).astype(np.int64)
        bound = ids < 0
        self._to = np.flatnonzero(~bound)
        self._from_data = ids[self._to] - 1  # into concat(A data, G data)
        data = np.zeros(len(ids))
        # -I on the lower bounds' rows, +I on the upper bounds' rows
        first_hi = d.n_eq + d.n_ineq + len(self._lo)
        data[bound] = np.where(probe.indices[bound] < first_hi, -1.0, 1.0)
        self._Acl = sp.csc_matrix((data, probe.indices, probe.indptr), shape=probe.shape)
        self._P = P
        self._b_bounds = np.concatenate((-lb[self._lo], ub[self._hi]))
        self._cones = [clarabel.ZeroConeT(d.n_eq), clarabel.NonnegativeConeT(d.n_ineq + len(self._lo) + len(self._hi))]

    def solve_canonical(self, tol: float) -> CanonicalSolution:
        d = self.sub.canonical
        self._Acl.data[self._to] = np.concatenate((d.A_data, d.G_data))[self._from_data]
        bcl = np.concatenate((d.b, d.h, self._b_bounds))
        s = clarabel.DefaultSettings()
        s.verbose = False
        s.tol_gap_abs = s.tol_gap_rel = s.tol_feas = s.tol_ktratio = tol
        s.max_iter = self.max_iter
        sol = clarabel.DefaultSolver(self._P, d.q, self._Acl, bcl, self._cones, s).solve()
        z = np.asarray(sol.z)
        m0, m1 = d.n_eq, d.n_eq + d.n_ineq
        z_lo, z_hi = np.zeros(d.n_var), np.zeros(d.n_var)
        z_lo[self._lo] = z[m1 : m1 + len(self._lo)]
        z_hi[self._hi] = z[m1 + len(self._lo) :]
        status = str(sol.status)
        return CanonicalSolution(np.asarray(sol.x), z[:m0], z[m0:m1], z_lo, z_hi,
                                 "solved" if status == "Solved" else status, int(sol.iterations))
