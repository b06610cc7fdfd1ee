"""PIQP (sparse proximal interior point) on the canonical QP.

The solver object is set up once per structure and then only updated: the sparsity pattern
never changes, so PIQP keeps its symbolic factorisation.  The scipy matrices handed to it are
built once, their data arrays being views of the direct data map's buffer, so a solve
constructs no matrix; the variable bounds never change and are passed at set-up only.
"""

from __future__ import annotations

import numpy as np
import piqp

from torchship.mpc._quiet import captured
from torchship.mpc.backends.base import CanonicalBackend, CanonicalSolution


class PIQPBackend(CanonicalBackend):
    name = "piqp"

    def __init__(self, sub, max_iter: int) -> None:
        super().__init__(sub, max_iter)
        d = sub.canonical
        self._P, self._A, self._G = d.matrices()
        self._solver: piqp.SparseSolver | None = None

    def reset(self) -> None:
        self._solver = None

    def solve_canonical(self, tol: float) -> CanonicalSolution:
        with captured("piqp"):  # its data warnings print whatever `verbose` says; the status says enough
            return self._solve_canonical(tol)

    def _solve_canonical(self, tol: float) -> CanonicalSolution:
        d = self.sub.canonical
        solver = self._solver
        if solver is None:
            solver = piqp.SparseSolver()
            s = solver.settings
            # the duality gap too: an interior input 1e-2 from its bound kept a 1e-5 multiplier
            s.check_duality_gap = True
            s.max_iter = self.max_iter
            s.verbose = False
            solver.setup(P=self._P, c=d.q, A=self._A, b=d.b, G=self._G, h_u=d.h, x_l=d.x_lb, x_u=d.x_ub)
            self._solver = solver
        else:
            solver.update(P=self._P, c=d.q, A=self._A, b=d.b, G=self._G, h_u=d.h)
        s = solver.settings
        s.eps_abs = s.eps_rel = s.eps_duality_gap_abs = s.eps_duality_gap_rel = tol
        status = solver.solve()
        r = solver.result
        name = getattr(status, "name", str(status))
        z = np.asarray(r.z_u) if hasattr(r, "z_u") else np.asarray(r.z)
        return CanonicalSolution(
            np.asarray(r.x), np.asarray(r.y), z, np.asarray(r.z_bl), np.asarray(r.z_bu),
            "solved" if name == "PIQP_SOLVED" else name, int(r.info.iter),
        )
