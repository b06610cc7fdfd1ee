r"""QP backends of :class:`~torchship.mpc.subproblem.QPSubproblem`: one interface, one file
per solver (the Riccati interior point's numba kernels in two private modules beside its own).

A backend solves the subproblem of one compiled structure,

.. code-block:: python

    backend.solve(values, hessian, pos_diag, tol) -> QPResult

with the arguments of :meth:`QPSubproblem.solve` (the structured linearisation: A, B, c, W,
qx, Wu, qu, Lt, x0, G, g, omega[, a], the curvature blocks [M*N, 9, 9] and the position
diagonal [M*(N+1), 2]) and returns the primal-dual point in the subproblem's layout and sign
convention.  ``reset()`` drops any state kept between solves (a solver's workspace).

The generic sparse solvers are :class:`CanonicalBackend`\ s: they read the QP

.. math::

    \min_x\ \tfrac12 x^\top P x + q^\top x \quad \text{s.t.}\quad A x = b,\ G x \le h,\
    x_l \le x \le x_u

in cvxpy's variable and constraint order from the subproblem's direct data map
(:class:`~torchship.mpc.subproblem.CanonicalData`), which writes it into fixed arrays (P upper
triangular CSC with the union pattern of cvxpy's P and the curvature blocks).  The structure-
exploiting interior point (:mod:`torchship.mpc.backends.riccati`) takes ``values``/``hessian``/
``pos_diag`` as they come (``solver="riccati"``), starts from the SQP's guess
(``accepts_guess``) and hands a QP it fails on to a second backend, PIQP.
"""

from __future__ import annotations

from torchship.mpc.backends.base import CanonicalBackend, CanonicalSolution, QPBackend

__all__ = ["BACKENDS", "CanonicalBackend", "CanonicalSolution", "QPBackend", "make_backend"]

#: backend name -> "module:class" (imported on first use: a solver package loads only when chosen)
BACKENDS = {
    "piqp": "torchship.mpc.backends.piqp:PIQPBackend",
    "clarabel": "torchship.mpc.backends.clarabel:ClarabelBackend",
    "riccati": "torchship.mpc.backends.riccati:RiccatiBackend",
}


def make_backend(name: str, sub, max_iter: int, **options) -> QPBackend:
    """The backend ``name`` for the subproblem ``sub`` (a :class:`QPSubproblem`), with its ``options``."""
    import importlib

    if name not in BACKENDS:
        raise ValueError(f"solver must be one of {tuple(BACKENDS)}, got {name!r}")
    module, cls = BACKENDS[name].split(":")
    return getattr(importlib.import_module(module), cls)(sub, max_iter, **options)
