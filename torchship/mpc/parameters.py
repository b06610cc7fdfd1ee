r"""The learnable parameters theta of the scenario-tree MPC (paper eq. MPC and Section "Simulation").

.. math::

    \theta = \{\theta^h, \Theta^l_1..\Theta^l_M, \Theta^V_1..\Theta^V_M, c_1..c_M, \omega, \omega_f, \gamma\},
    \qquad B_{k,i}(\theta) = B^f_{k,N}(\theta) = \theta^h_k,

    l_k(x, u) = (x - X_{ref})^\top \mathrm{diag}(\Theta^{l,x}_k) (x - X_{ref})
               + u^\top \mathrm{diag}(\Theta^{l,u}_k) u,\qquad
    V^f_k(x) = (x - X_{ref})^\top \mathrm{diag}(\Theta^V_k) (x - X_{ref})
               + c_k \left(\sqrt{\|p - p_{ref}\|^2 + \epsilon^2} - \epsilon\right).

The paper writes the costs as "weighted vector norms"; we take the squared weighted norm, which
keeps every SQP subproblem a QP; the terminal cost may add the norm itself on the position
error (smoothed; ``terminal_distance_weights`` c_k, default 0), the shape of a time-to-go
(see :class:`QuadraticTerminalCost`).  The SQP models it by its gradient and Hessian, which
is PSD: each subproblem stays a QP (its only nonconvexity is the dynamics' curvature).  Positivity is kept by a *projection* (:meth:`project_`) that
the trainer calls after each optimiser step, not by a reparametrisation, so that a plain SGD
step is exactly the paper's update theta <- theta + alpha delta grad_theta Q (eq. Qlearning).

The terminal cost is any :class:`TerminalCost` module; :class:`QuadraticTerminalCost` is the
paper's.  A neural V^f(x) (an MLP, an input-convex network) is one line:
``MPCParameters(..., terminal_cost=NeuralTerminalCost(my_net))``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Iterable, Sequence

import numpy as np
import torch
from numba import njit
from torch import Tensor, nn

from torchship.mpc._ops import ops_of

__all__ = ["Bound", "MPCParameters", "TerminalCost", "QuadraticTerminalCost", "NeuralTerminalCost",
           "quadratic_terminal", "tightened_radii", "tightening_scale"]

DTYPE = torch.float64


@dataclass(frozen=True)
class Bound:
    """The range of one part of theta: ``lower <= x`` (``lower < x`` when ``strict``) and ``x <= upper``."""

    lower: float = 0.0
    strict: bool = False
    upper: float | None = None

    def __str__(self) -> str:
        if self.upper is not None:
            return f"in {'(' if self.strict else '['}{self.lower:g}, {self.upper:g}]"
        return f"{'>' if self.strict else '>='} {self.lower:g}"

    def holds(self, t: Tensor) -> bool:
        """Every entry of ``t`` is finite and in range."""
        ok = bool(torch.isfinite(t).all()) and not bool(((t <= self.lower) if self.strict else (t < self.lower)).any())
        return ok and (self.upper is None or not bool((t > self.upper).any()))

    def clamp_(self, t: Tensor, margin: float) -> None:
        """Project ``t`` in place onto the range; a strict lower bound is kept ``margin`` inside."""
        t.clamp_(min=self.lower + margin if self.strict else self.lower, max=self.upper)


def tightening_scale(theta_h: Any) -> np.ndarray:
    """sqrt(1 + theta^h): the tightened ellipse h(p) + theta^h = 0 is the inflated one scaled by it.

    h = 1 - |z|^2 with z the position in the inflated ellipse's axes, so the tightened boundary
    is |z|^2 = 1 + theta^h.  Negative entries count as 0 (theta^h >= 0 is theta's bound).
    """
    return np.sqrt(1.0 + np.maximum(np.asarray(theta_h, dtype=float), 0.0))


def tightened_radii(radii: Any, theta_h: Any) -> np.ndarray:
    """Semi-axes [..., 2] of the tightened ellipses from the inflated ``radii`` [..., 2] and ``theta_h`` [...]."""
    return np.asarray(radii, dtype=float) * tightening_scale(theta_h)[..., None]


class TerminalCost(nn.Module):
    """V^f(x): maps terminal states x [M, 6] (one per scenario) to costs [M].

    Subclasses may override :meth:`quadratic_model`; the default takes the exact gradient and
    Hessian with torch.func (the SQP clips the Hessian to PSD).
    """

    def quadratic_model(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """(V [M], dV/dx [M, 6], d2V/dx2 [M, 6, 6]) at x [M, 6], detached.

        Derivatives of the *sum* over the rows, evaluated on the whole batch: each row's cost
        depends on its own state only, so the Hessian is block diagonal and its blocks are the
        rows' Hessians -- also for a module with per-scenario parameters (row k uses
        scenario k's), which a row-at-a-time evaluation would get wrong.
        """
        params = {k: v.detach() for k, v in self.named_parameters()}
        buffers = dict(self.named_buffers())

        def total(xs: Tensor) -> Tensor:
            return torch.func.functional_call(self, (params, buffers), (xs,)).reshape(-1).sum()

        x = x.detach()
        with torch.no_grad():
            value = self.forward(x)
        grad = torch.func.grad(total)(x)
        hess = torch.func.hessian(total)(x)  # [M, 6, M, 6]
        return value, grad, hess.diagonal(dim1=0, dim2=2).permute(2, 0, 1)


class QuadraticTerminalCost(TerminalCost):
    r"""The paper's terminal cost, V^f_k(x) = e^T diag(Theta^V_k) e + c_k (sqrt(|e_p|^2 + eps^2) - eps),
    e = x - X_ref, e_p its position part.

    The paper writes a "weighted vector norm"; the first term is its squared form on every
    state, the second (``distance_weights`` c_k >= 0, default 0: the pure quadratic) the norm
    itself on the position, smoothed within ``smoothing`` eps (m) of the target.  A norm of
    the distance is the shape of a time-to-go (cost per metre), a square is not: with the
    economic stage cost L (time + energy) only the norm lets V_theta(s) - V_theta(s+) be
    about constant along a mission, which is what a TD error compares it with.
    """

    def __init__(
        self,
        weights: Tensor,
        x_ref: Tensor,
        distance_weights: Tensor | Sequence[float] | None = None,
        smoothing: float = 1.0,
    ) -> None:
        super().__init__()
        self.weights = nn.Parameter(torch.as_tensor(weights, dtype=DTYPE).clone())
        M = self.weights.shape[0]
        c = torch.zeros(M, dtype=DTYPE) if distance_weights is None else distance_weights
        self.distance_weights = nn.Parameter(_checked(c, (M,), "distance_weights"))
        if not (isinstance(smoothing, (int, float)) and smoothing > 0):
            raise ValueError(f"smoothing must be > 0 (m), got {smoothing!r}")
        self.smoothing = float(smoothing)
        self.register_buffer("x_ref", torch.as_tensor(x_ref, dtype=DTYPE).clone())

    def forward(self, x: Tensor) -> Tensor:
        return quadratic_terminal(x, self.x_ref, self.weights, self.distance_weights, self.smoothing)

    def quadratic_model(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        V, g, H = self.model_np(x.detach().numpy())
        return torch.from_numpy(V), torch.from_numpy(g), torch.from_numpy(H)

    def numpy_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """(weights [M, 6], distance_weights [M], x_ref [6], smoothing) as numpy, detached:
        the arguments of :func:`quadratic_terminal_np` / :func:`quadratic_terminal_model_np`
        (a solver takes them once per solve; theta is fixed within one)."""
        return (self.weights.detach().numpy(), self.distance_weights.detach().numpy(), self.x_ref.numpy(),
                self.smoothing)

    def model_np(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(V [M], dV/dx [M, 6], d2V/dx2 [M, 6, 6]) in closed form (numpy): the SQP's model."""
        return quadratic_terminal_model_np(x, *self.numpy_arrays())

    @property
    def is_quadratic(self) -> bool:
        """No distance term: V^f is exactly its quadratic model (a diagonal Hessian)."""
        return not bool((self.distance_weights.detach() != 0).any())


def quadratic_terminal(x: Any, x_ref: Any, weights: Any, distance_weights: Any, smoothing: float) -> Any:
    """V^f_k(x) = e^T diag(w_k) e + c_k (sqrt(|e_p|^2 + eps^2) - eps), e = x - x_ref, on
    x [M, 6] (numpy, torch with any leading dimensions, or CasADi SX) -> [M]: the one
    definition of :class:`QuadraticTerminalCost`, which IPOPT's NLP is built from too; the
    compiled rows below are tested equal to it."""
    ops = ops_of(x)
    e = x - ops.const(x_ref, x.shape)
    ep = ops.cols(e, 0, 2)
    dist = ops.sqrt(ops.rowsum(ep * ep) + smoothing * smoothing) - smoothing
    return ops.rowsum(weights * e * e) + distance_weights * dist


@njit(cache=True, inline="always")
def _terminal_row(x: np.ndarray, k: int, w: np.ndarray, c: np.ndarray, x_ref: np.ndarray, eps: float):
    """(V, rho) of scenario k: V = sum w e^2 + c (rho - eps), rho = sqrt(|e_p|^2 + eps^2)."""
    acc = 0.0
    for j in range(6):
        e = x[k, j] - x_ref[j]
        acc += w[k, j] * e * e
    ex, ey = x[k, 0] - x_ref[0], x[k, 1] - x_ref[1]
    rho = np.sqrt(ex * ex + ey * ey + eps * eps)
    return acc + c[k] * (rho - eps), rho


@njit(cache=True)
def quadratic_terminal_np(x: np.ndarray, w: np.ndarray, c: np.ndarray, x_ref: np.ndarray, eps: float) -> np.ndarray:
    """:class:`QuadraticTerminalCost` V [M] at x [M, 6] from its :meth:`~QuadraticTerminalCost.numpy_arrays`
    (compiled: the SQP's merit evaluates it twice per step)."""
    V = np.empty(x.shape[0])
    for k in range(x.shape[0]):
        V[k] = _terminal_row(x, k, w, c, x_ref, eps)[0]
    return V


@njit(cache=True)
def quadratic_terminal_model_np(
    x: np.ndarray, w: np.ndarray, c: np.ndarray, x_ref: np.ndarray, eps: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(V [M], dV/dx [M, 6], d2V/dx2 [M, 6, 6]) of :class:`QuadraticTerminalCost` in closed form:
    diag(2 w) plus, on (x, y), the smoothed norm's Hessian c/rho (I - e e^T / rho^2) (PSD,
    rank 2)."""
    M = x.shape[0]
    V, g, H = np.empty(M), np.empty((M, 6)), np.zeros((M, 6, 6))
    for k in range(M):
        V[k], rho = _terminal_row(x, k, w, c, x_ref, eps)
        for j in range(6):
            g[k, j] = 2.0 * w[k, j] * (x[k, j] - x_ref[j])
            H[k, j, j] = 2.0 * w[k, j]
        ex, ey = x[k, 0] - x_ref[0], x[k, 1] - x_ref[1]
        cr = c[k] / rho
        g[k, 0] += cr * ex
        g[k, 1] += cr * ey
        r2 = rho * rho
        H[k, 0, 0] += cr * (1.0 - ex * ex / r2)
        H[k, 1, 1] += cr * (1.0 - ey * ey / r2)
        H[k, 0, 1] -= cr * ex * ey / r2
        H[k, 1, 0] -= cr * ex * ey / r2
    return V, g, H


@njit(cache=True)
def quadratic_terminal_factor(H: np.ndarray, scale: float) -> np.ndarray:
    """Lt [M, 6, 6] with |Lt dx|^2 = scale dx^T H dx for the closed form's Hessians H
    (:func:`quadratic_terminal_model_np`: PSD, diagonal but for the (x, y) block): the square
    roots of the diagonal and a Cholesky factor of the 2x2 block (its PSD limit at a zero
    pivot).  The QP takes the terminal cost as |Lt x_N|^2."""
    M = H.shape[0]
    Lt = np.zeros((M, 6, 6))
    for k in range(M):
        for j in range(2, 6):
            Lt[k, j, j] = np.sqrt(max(scale * H[k, j, j], 0.0))
        a, b, d = scale * H[k, 0, 0], scale * H[k, 0, 1], scale * H[k, 1, 1]
        if a > 0.0:
            la = np.sqrt(a)
            Lt[k, 0, 0] = la
            Lt[k, 0, 1] = b / la
            Lt[k, 1, 1] = np.sqrt(max(d - b * b / a, 0.0))
        else:  # PSD: b = 0 when a = 0
            Lt[k, 1, 1] = np.sqrt(max(d, 0.0))
    return Lt


class NeuralTerminalCost(TerminalCost):
    """Wraps any ``nn.Module`` net(x [..., 6]) -> [...] or [..., 1] as a terminal cost."""

    def __init__(self, net: nn.Module) -> None:
        super().__init__()
        self.net = net.to(DTYPE)

    def forward(self, x: Tensor) -> Tensor:
        out = self.net(x)
        return out.reshape(x.shape[:-1])


def _checked(value: Sequence[float] | Tensor | float, shape: tuple[int, ...], name: str,
             bound: Bound = Bound()) -> Tensor:
    """``value`` broadcast to ``shape`` as a new float64 tensor, or a ValueError naming ``name`` and its range."""
    t = torch.as_tensor(value, dtype=DTYPE)
    try:
        t = t.expand(shape).clone()
    except RuntimeError:
        raise ValueError(f"{name} must broadcast to shape {shape}, got {tuple(t.shape)}") from None
    if not bound.holds(t):
        raise ValueError(f"{name} must be finite and {bound}, got {t.tolist()}")
    return t


class MPCParameters(nn.Module):
    """theta: tightening, stage/terminal weights, slack weights, discount.

    Args:
        num_scenarios: M.
        num_obstacles: N_o.
        x_ref: reference state X_ref [6] (the target).
        theta_h: tightening [M, N_o] (or broadcastable), >= 0.
        state_weights: Theta^{l,x} [M, 6], >= 0.  input_weights: Theta^{l,u} [M, 3], > 0.
        terminal_cost: a :class:`TerminalCost`; default :class:`QuadraticTerminalCost` with
            ``terminal_weights`` [M, 6], ``terminal_distance_weights`` [M] (>= 0, default 0)
            and ``terminal_smoothing`` (m, > 0); these three are ignored when ``terminal_cost``
            is given.
        omega, omega_f: slack weights [N_o] for stages < N and the terminal stage, > 0.
        gamma: discount in (0, 1].
        learn: names of the learnable parts among ``theta_h``, ``state_weights``,
            ``input_weights``, ``terminal``, ``omega``, ``omega_f``, ``gamma``.
        min_weight: lower bound that :meth:`project_` keeps strictly positive weights at.

    Every range is :attr:`BOUNDS`'s, which the constructor, :meth:`project_`, :meth:`check` and
    the experiment's configuration schema all read.

    The default weights balance a 1e-3 m^-2 position weight against 1e-2 N^-2 on the thrusts:
    with inputs nearly free (1e-3 against 1e-2 on positions) the optimum is bang-bang on an
    open-loop unstable ship and warm-started SQP needed 20-100 iterations instead of ~5.
    """

    PARTS = ("theta_h", "state_weights", "input_weights", "terminal", "omega", "omega_f", "gamma")

    #: each part's range, by constructor argument; strictly positive parts keep the
    #: subproblems strictly convex (input weights) and the slacks priced (omega, omega_f)
    BOUNDS: dict[str, Bound] = {
        "theta_h": Bound(0.0),
        "state_weights": Bound(0.0),
        "input_weights": Bound(0.0, strict=True),
        "terminal_weights": Bound(0.0),
        "terminal_distance_weights": Bound(0.0),
        "omega": Bound(0.0, strict=True),
        "omega_f": Bound(0.0, strict=True),
        "gamma": Bound(0.0, strict=True, upper=1.0),
    }
    #: where a quadratic terminal cost keeps the two terminal parts
    _TERMINAL = {"terminal_weights": "weights", "terminal_distance_weights": "distance_weights"}

    def __init__(
        self,
        num_scenarios: int,
        num_obstacles: int,
        x_ref: Sequence[float] | Tensor,
        theta_h: Sequence[float] | Tensor | float = 0.2,
        state_weights: Sequence[float] | Tensor = (1e-3, 1e-3, 0.0, 1e-4, 1e-4, 1e-4),
        input_weights: Sequence[float] | Tensor = (1e-2, 1e-2, 1e-2),
        terminal_weights: Sequence[float] | Tensor = (1e-2, 1e-2, 0.0, 1e-3, 1e-3, 1e-3),
        terminal_distance_weights: Sequence[float] | Tensor | float = 0.0,
        terminal_smoothing: float = 1.0,
        terminal_cost: TerminalCost | None = None,
        omega: Sequence[float] | Tensor | float = 1000.0,
        omega_f: Sequence[float] | Tensor | float = 1000.0,
        gamma: float = 1.0,
        learn: Iterable[str] = ("theta_h",),
        min_weight: float = 1e-6,
    ) -> None:
        super().__init__()
        M, No = num_scenarios, num_obstacles
        x_ref_t = torch.as_tensor(x_ref, dtype=DTYPE)
        if x_ref_t.shape != (6,) or not bool(torch.isfinite(x_ref_t).all()):
            raise ValueError(f"x_ref must be a finite [6] state, got {x_ref_t.tolist()}")
        if not min_weight > 0:
            raise ValueError(f"min_weight must be > 0, got {min_weight}")
        self.num_scenarios, self.num_obstacles, self.min_weight = M, No, float(min_weight)
        self.register_buffer("x_ref", x_ref_t.clone())
        B = self.BOUNDS
        self.theta_h = nn.Parameter(_checked(theta_h, (M, No), "theta_h", B["theta_h"]))
        self.state_weights = nn.Parameter(_checked(state_weights, (M, 6), "state_weights", B["state_weights"]))
        self.input_weights = nn.Parameter(_checked(input_weights, (M, 3), "input_weights", B["input_weights"]))
        self.omega = nn.Parameter(_checked(omega, (No,), "omega", B["omega"]))
        self.omega_f = nn.Parameter(_checked(omega_f, (No,), "omega_f", B["omega_f"]))
        self.gamma = nn.Parameter(_checked(float(gamma), (), "gamma", B["gamma"]))
        if terminal_cost is None:
            terminal_cost = QuadraticTerminalCost(
                _checked(terminal_weights, (M, 6), "terminal_weights", B["terminal_weights"]), x_ref_t,
                _checked(terminal_distance_weights, (M,), "terminal_distance_weights", B["terminal_distance_weights"]),
                terminal_smoothing,
            )
        if not isinstance(terminal_cost, TerminalCost):
            raise TypeError("terminal_cost must be a TerminalCost (wrap a plain module in NeuralTerminalCost)")
        self.terminal_cost = terminal_cost
        self.set_learnable(learn)

    def nlp_parameters(self) -> dict[str, Tensor]:
        """theta's tensors but the terminal cost's, by name (``theta_h``, ``state_weights``,
        ``input_weights``, ``omega``, ``omega_f``, ``gamma``): what
        :meth:`ScenarioTreeNLP.row_weights <torchship.mpc.nlp.ScenarioTreeNLP.row_weights>` takes."""
        return {k: v for k, v in self.named_parameters() if "." not in k}

    def set_learnable(self, parts: Iterable[str]) -> None:
        """Make exactly ``parts`` learnable (requires_grad), the rest fixed."""
        parts = set(parts)
        unknown = parts - set(self.PARTS)
        if unknown:
            raise ValueError(f"unknown learnable part(s) {sorted(unknown)}; choose from {self.PARTS}")
        for name in self.PARTS:
            flag = name in parts
            if name == "terminal":
                for p in self.terminal_cost.parameters():
                    p.requires_grad_(flag)
            else:
                getattr(self, name).requires_grad_(flag)

    def bounded(self) -> dict[str, Tensor]:
        """The bounded tensors by their :attr:`BOUNDS` name (a quadratic terminal cost's two
        included; a neural one has no bounds)."""
        out = {name: getattr(self, name) for name in self.BOUNDS if name not in self._TERMINAL}
        if isinstance(self.terminal_cost, QuadraticTerminalCost):
            out.update({name: getattr(self.terminal_cost, attr) for name, attr in self._TERMINAL.items()})
        return out

    @torch.no_grad()
    def project_(self) -> None:
        """Project onto :attr:`BOUNDS` (a strict lower bound kept ``min_weight`` inside).

        Call after each optimiser step.
        """
        for name, t in self.bounded().items():
            self.BOUNDS[name].clamp_(t, self.min_weight)

    def check(self) -> None:
        """Raise a ValueError naming the field if theta is not finite or out of :attr:`BOUNDS`."""
        for name, t in self.bounded().items():
            if not self.BOUNDS[name].holds(t.detach()):
                raise ValueError(f"{name} must be finite and {self.BOUNDS[name]}, got {t.detach().tolist()}")
        for name, p in self.terminal_cost.named_parameters():
            if not bool(torch.isfinite(p).all()):
                raise ValueError(f"terminal_cost.{name} contains NaN or inf")
