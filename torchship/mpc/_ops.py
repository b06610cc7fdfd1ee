"""The few array operations the NLP's definition needs, for numpy, torch and CasADi alike.

:mod:`torchship.mpc.nlp` writes the objective, the obstacle functions and the Lagrangian of
eq. MPC once, on row-major 2-D arrays (one row per (scenario, stage)); the same lines then run
on numpy arrays (the SQP), on torch tensors (autograd to theta) and on CasADi SX matrices
(IPOPT's NLP).  Plain arithmetic (+, -, *, scalar powers) is common to the three; what is not
-- sums over an axis, row gathers, outer products (CasADi does not broadcast), constants --
goes through :func:`ops_of`.  The vessel's forces do the same with arithmetic alone
(:func:`torchship.vessel.model.hydrodynamic_forces`).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

__all__ = ["ops_of"]


class _Numpy:
    """numpy: arrays of any rank, sums over the last axis."""

    sqrt = staticmethod(np.sqrt)

    @staticmethod
    def const(a: Any, shape: tuple[int, ...]) -> np.ndarray:
        return np.broadcast_to(np.asarray(a, dtype=float), shape)

    @staticmethod
    def rows(a: Any, index: np.ndarray) -> Any:
        return a[index]

    @staticmethod
    def cols(a: Any, lo: int, hi: int) -> Any:
        return a[..., lo:hi]

    @staticmethod
    def col(a: Any, j: int) -> Any:
        return a[..., j]

    @staticmethod
    def rowsum(a: Any) -> Any:
        return a.sum(-1)

    @staticmethod
    def total(a: Any) -> Any:
        return a.sum()

    @staticmethod
    def outer(a: Any, b: Any) -> Any:
        return np.multiply.outer(a, b)

    @staticmethod
    def powers(g: Any, n: int) -> Any:
        return g ** np.arange(n)


class _Torch(_Numpy):
    """torch: as numpy; constants become float64 tensors."""

    sqrt = staticmethod(torch.sqrt)

    @staticmethod
    def const(a: Any, shape: tuple[int, ...]) -> torch.Tensor:
        return torch.as_tensor(a, dtype=torch.float64).expand(shape)

    @staticmethod
    def rows(a: Any, index: np.ndarray) -> Any:
        return a[torch.as_tensor(index)]

    @staticmethod
    def outer(a: Any, b: Any) -> Any:
        return torch.outer(torch.as_tensor(a, dtype=torch.float64), torch.as_tensor(b, dtype=torch.float64))

    @staticmethod
    def powers(g: Any, n: int) -> Any:
        return g ** torch.arange(n, dtype=torch.float64)


class _CasADi:
    """CasADi SX: 2-D matrices only (vectors are columns), no broadcasting but by scalars."""

    @staticmethod
    def _m(a: Any) -> Any:
        import casadi as ca

        return ca.DM(np.asarray(a, dtype=float)) if isinstance(a, (np.ndarray, list, tuple)) else a

    @staticmethod
    def sqrt(a: Any) -> Any:
        import casadi as ca

        return ca.sqrt(a)

    @staticmethod
    def const(a: Any, shape: tuple[int, ...]) -> Any:
        import casadi as ca

        return ca.DM(np.broadcast_to(np.asarray(a, dtype=float), shape))

    @staticmethod
    def rows(a: Any, index: np.ndarray) -> Any:
        return a[np.asarray(index).tolist(), :]

    @staticmethod
    def cols(a: Any, lo: int, hi: int) -> Any:
        return a[:, lo:hi]

    @staticmethod
    def col(a: Any, j: int) -> Any:
        return a[:, j]

    @staticmethod
    def rowsum(a: Any) -> Any:
        import casadi as ca

        return ca.sum2(a)

    @staticmethod
    def total(a: Any) -> Any:
        import casadi as ca

        return ca.sum1(ca.sum2(a))

    @classmethod
    def outer(cls, a: Any, b: Any) -> Any:
        import casadi as ca

        return ca.mtimes(cls._m(a), cls._m(b).T)

    @staticmethod
    def powers(g: Any, n: int) -> Any:
        import casadi as ca

        return ca.vertcat(*[g**i for i in range(n)])


def ops_of(x: Any) -> type[_Numpy] | type[_CasADi]:
    """The operations for ``x``'s kind: a torch tensor, a CasADi matrix or a numpy array."""
    if isinstance(x, torch.Tensor):
        return _Torch
    if type(x).__module__.startswith("casadi"):
        return _CasADi
    return _Numpy
