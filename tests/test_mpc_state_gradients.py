"""Gradients of V, Q and pi in the initial state s and the fixed action a, against central
finite differences in float64: dV/ds and dQ/da are the multipliers of eq. state-cons and
eq. action-cons, d pi/ds and d x*/d(s, a) the KKT system's vjp with one more right-hand side."""

import pytest
import torch

import torchship as ts
from torchship.mpc import SQPSettings

DT = torch.float64
H = 1e-6  # central differences of solves converged to 1e-10: errors ~1e-7 of the values' scale

# obstacle constraints strictly active (NEAR); active and input bounds on both sides (FAST);
# far from the obstacles (START: no obstacle multiplier)
NEAR = torch.tensor([7.0, 3.0, 0.1, 0.8, 0.0, 0.0], dtype=DT)
FAST = torch.tensor([6.5, 3.5, 0.1, 1.3, 0.0, 0.0], dtype=DT)
START = torch.tensor([0.0, 0.0, 0.245, 0.3, 0.0, 0.0], dtype=DT)
STATES = {"near": (NEAR, True), "fast": (FAST, True), "start": (START, False)}


@pytest.fixture(scope="module")
def mpc():
    sqp = SQPSettings(kkt_tol=1e-10, max_iter=200)
    return ts.ScenarioTreeMPC.paper(ts.Mission.paper(0), horizon=8, sqp=sqp, qp_tol=1e-12,
                                    theta_kwargs={"theta_h": 0.3})


def _central(f, x0: torch.Tensor) -> torch.Tensor:
    """[*f's shape, n]: central differences of f at x0 [n], each solve cold."""
    cols = []
    for i in range(x0.numel()):
        e = torch.zeros_like(x0)
        e[i] = H
        cols.append((f(x0 + e) - f(x0 - e)) / (2 * H))
    return torch.stack(cols, -1)


def _jacobian(y: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    rows = [torch.autograd.grad(y.reshape(-1)[i], x, retain_graph=True)[0] for i in range(y.numel())]
    return torch.stack(rows).reshape(*y.shape, x.numel())


def _close(got: torch.Tensor, want: torch.Tensor, rel: float = 1e-4) -> None:
    scale = max(1.0, float(want.abs().max()))
    assert float((got - want).abs().max()) <= rel * scale, (got, want)


@pytest.mark.parametrize("name", list(STATES))
def test_value_and_policy_gradients_in_the_state(mpc, name):
    s0, obstacle_active = STATES[name]
    s = s0.clone().requires_grad_(True)
    v = mpc.value(s, warm_start=None)
    assert v.status == "converged"
    assert (float(v.duals["obstacles"].max()) > 1e-6) == obstacle_active
    solve = lambda x: mpc.value(x, warm_start=None)  # noqa: E731
    _close(torch.autograd.grad(v.value, s, retain_graph=True)[0], _central(lambda x: solve(x).value.detach(), s0))
    _close(_jacobian(v.action, s), _central(lambda x: solve(x).action.detach(), s0))
    # a prediction further down the horizon: the whole primal solution follows s
    _close(_jacobian(v.states[1, 4], s), _central(lambda x: solve(x).states[1, 4].detach(), s0))


@pytest.mark.parametrize("name", ["near", "start"])
def test_q_gradients_in_the_action_and_the_state(mpc, name):
    s0, _ = STATES[name]
    pi = mpc.value(s0, warm_start=None).action.detach()
    lo, hi = mpc.vessel.a_min + 0.05, mpc.vessel.a_max - 0.05
    a0 = torch.minimum(torch.maximum(pi + torch.tensor([0.3, 0.5, 0.3], dtype=DT), lo), hi)
    x0 = torch.cat((a0, s0)).requires_grad_(True)
    q = mpc.q_value(x0[3:], x0[:3], warm_start=None)
    assert q.status == "converged"
    solve = lambda x: mpc.q_value(x[3:], x[:3], warm_start=None)  # noqa: E731
    _close(torch.autograd.grad(q.value, x0, retain_graph=True)[0], _central(lambda x: solve(x).value.detach(), x0.detach()))
    _close(_jacobian(q.states[0, 2], x0), _central(lambda x: solve(x).states[0, 2].detach(), x0.detach()))
    # the fixed first input is a itself
    assert torch.equal(_jacobian(q.action, x0)[:, :3], torch.eye(3, dtype=DT))


def test_at_the_policy_dq_da_vanishes_and_dq_ds_is_dv_ds(mpc):
    """Q(s, pi(s)) = V(s) for every s, and a = pi(s) is Q's minimiser in a (no input bound
    active at START): dQ/da = 0 and dQ/ds = dV/ds."""
    s = START.clone().requires_grad_(True)
    v = mpc.value(s, warm_start=None)
    g_v = torch.autograd.grad(v.value, s)[0]
    a = v.action.detach().clone().requires_grad_(True)
    q = mpc.q_value(s, a, warm_start=None)
    g_a, g_s = torch.autograd.grad(q.value, (a, s))
    assert float(g_a.abs().max()) < 1e-6 * float(g_v.abs().max())
    _close(g_s, g_v, rel=1e-6)


def test_batched_states_carry_their_own_state_gradients(mpc):
    states = torch.stack((NEAR, START)).requires_grad_(True)
    v = mpc.value(states, warm_start=None)
    g = torch.autograd.grad(v.value.sum(), states)[0]
    for b, s0 in enumerate((NEAR, START)):
        s = s0.clone().requires_grad_(True)
        _close(g[b], torch.autograd.grad(mpc.value(s, warm_start=None).value, s)[0], rel=1e-9)

