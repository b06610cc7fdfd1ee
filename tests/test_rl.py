"""torchship.rl: the TD update against the paper's hand formula, exploration, the skip rules."""

from __future__ import annotations

import math

import pytest
import torch

import torchship as ts
from torchship.mpc import SQPSettings
from torchship.rl import (
    GaussianExploration,
    NoExploration,
    OrnsteinUhlenbeckExploration,
    QLearningUpdate,
    td_error,
    td_loss,
)

DT = torch.float64
LO = torch.tensor([-2.0, 0.0, 0.0], dtype=DT)
HI = torch.tensor([2.0, 8.0, 8.0], dtype=DT)
# 3 m south-west of obstacle 1, heading at it: the tightened constraints are active, so
# grad_theta Q = sum of obstacle multipliers is nonzero
NEAR_OBSTACLE = torch.tensor([7.0, 3.0, 0.1, 0.8, 0.0, 0.0], dtype=DT)


@pytest.fixture(scope="module")
def mpc() -> ts.ScenarioTreeMPC:
    mission = ts.Mission.paper(0)
    return ts.ScenarioTreeMPC.paper(mission, horizon=6, sqp=SQPSettings(kkt_tol=1e-7, max_iter=100),
                                    theta_kwargs={"theta_h": 0.3, "learn": ("theta_h", "state_weights")})


# ---------------------------------------------------------------------- TD error and update
def test_td_error_detaches_the_target_and_zeroes_terminal_values():
    theta = torch.tensor(2.0, dtype=DT, requires_grad=True)
    q, v_next = 3.0 * theta, 5.0 * theta
    delta = td_error(1.5, v_next, q, gamma=0.9)
    assert float(delta.detach()) == pytest.approx(1.5 + 0.9 * 10.0 - 6.0)
    (g,) = torch.autograd.grad(td_loss(delta), theta)
    assert float(g) == pytest.approx(-float(delta.detach()) * 3.0)  # only through Q: -delta dQ/dtheta
    assert float(td_error(1.5, v_next, q, terminal=True).detach()) == pytest.approx(1.5 - 6.0)
    with pytest.raises(ValueError, match="gamma"):
        td_error(1.0, 0.0, q, gamma=0.0)


def test_sgd_step_equals_the_papers_update_on_the_mpc(mpc):
    """theta <- theta + alpha delta grad_theta Q (eq. Qlearning), with grad Q from the MPC."""
    lr, cost = 1e-4, 21.3
    a = torch.tensor([0.5, 6.0, 5.0], dtype=DT)
    # closer than NEAR_OBSTACLE: within this 3 s horizon the tightened obstacle is active, so
    # theta^h has a real gradient (at NEAR_OBSTACLE its multipliers are ~1e-12)
    s = torch.tensor([7.5, 3.5, 0.1, 0.8, 0.0, 0.0], dtype=DT)
    s_next = mpc.vessel.step(s, a, mpc.dt)
    params = [p for p in mpc.theta.parameters() if p.requires_grad]
    before = [p.detach().clone() for p in params]
    q = mpc.q_value(s, a, warm_start=None)
    v = mpc.value(s_next, warm_start=None)
    assert q.ok and v.ok
    grad_q = torch.autograd.grad(q.value, params, retain_graph=True)
    delta = cost + float(v.value.detach()) - float(q.value.detach())
    assert min(float(g.abs().max()) for g in grad_q) > 1e-3  # every part has a real gradient
    opt = torch.optim.SGD(params, lr=lr)
    res = QLearningUpdate(opt, project=mpc.theta.project_)(cost, q.value, v.value, ok=True)
    assert res.applied and res.skipped is None and res.delta == pytest.approx(delta, rel=1e-12)
    for p, p0, g in zip(params, before, grad_q):
        expected = torch.clamp(p0 + lr * delta * g, min=0.0)  # + the projection theta >= 0
        torch.testing.assert_close(p.detach(), expected, rtol=1e-12, atol=1e-15)
        assert not torch.equal(p.detach(), p0)
    with torch.no_grad():
        for p, p0 in zip(params, before):
            p.copy_(p0)


def _toy(value: float = 1.0):
    theta = torch.nn.Parameter(torch.tensor([value, 2.0], dtype=DT))
    return theta, torch.optim.SGD([theta], lr=0.1)


def test_update_projects_and_clips():
    theta, opt = _toy()
    upd = QLearningUpdate(opt, project=lambda: theta.data.clamp_(min=0.0), max_grad_norm=1.0)
    q = (theta * torch.tensor([30.0, 40.0], dtype=DT)).sum()  # grad Q = [30, 40], |.| = 50
    res = upd(200.0, q, 0.0)  # delta = 200 - 110 = 90: gradient norm 90 * 50 = 4500 -> 1
    assert res.applied and res.clipped and res.grad_norm == pytest.approx(4500.0)
    # step = lr * clipped(delta grad Q) = 0.1 * [0.6, 0.8]
    torch.testing.assert_close(theta.detach(), torch.tensor([1.06, 2.08], dtype=DT))
    upd.max_grad_norm = None
    q = (theta * torch.tensor([30.0, 40.0], dtype=DT)).sum()
    res = upd(-10.0, q, 0.0)  # delta = -10 - 115.0: theta - 0.1 * 125 * [30, 40] < 0 -> projected to 0
    assert res.applied and not res.clipped
    assert torch.equal(theta.detach(), torch.zeros(2, dtype=DT))


def test_clipping_is_per_parameter_group():
    a = torch.nn.Parameter(torch.tensor([1.0], dtype=DT))
    b = torch.nn.Parameter(torch.tensor([1.0, 1.0], dtype=DT))
    opt = torch.optim.SGD([{"params": [a], "lr": 0.1}, {"params": [b], "lr": 0.01}])
    upd = QLearningUpdate(opt, max_grad_norm=1.0)
    q = 0.5 * a.sum() + 300.0 * b[0] + 400.0 * b[1]  # grad Q: a 0.5, b [300, 400] (norm 500)
    res = upd(q.detach() + 1.0, q, 0.0)  # delta = 1: a's gradient is kept, b's scaled to norm 1
    assert res.applied and res.clipped
    torch.testing.assert_close(a.detach(), torch.tensor([1.0 + 0.1 * 0.5], dtype=DT))
    torch.testing.assert_close(b.detach(), torch.tensor([1.0 + 0.01 * 0.6, 1.0 + 0.01 * 0.8], dtype=DT))


@pytest.mark.parametrize("case", ["failed", "nan_delta", "inf_grad", "no_grad", "nan_theta"])
def test_unsafe_updates_are_skipped_counted_and_leave_theta_alone(case):
    theta, opt = _toy()
    upd = QLearningUpdate(opt)
    before = theta.detach().clone()
    q = (theta * theta).sum()
    kwargs = {}
    cost = 1.0
    if case == "failed":
        kwargs["ok"] = False
        reason = "solve_failed"
    elif case == "nan_delta":
        cost, reason = math.nan, "nonfinite_delta"
    elif case == "inf_grad":
        with torch.no_grad():
            theta[0] = 0.0
        before = theta.detach().clone()
        q = theta.sqrt().sum()  # a finite value, but d sqrt(x)/dx = inf at 0
        reason = "nonfinite_grad"
    elif case == "no_grad":
        q = q.detach()
        reason = "no_gradient"
    else:
        opt.param_groups[0]["lr"] = math.inf
        reason = "nonfinite_theta"
    res = upd(cost, q, 0.0, **kwargs)
    assert not res.applied and res.skipped == reason
    assert upd.counts[reason] == 1 and upd.counts["applied"] == 0
    assert torch.equal(theta.detach(), before)
    assert bool(torch.isfinite(theta).all())


def test_failed_mpc_solve_is_skipped(mpc):
    """A solve stopped before convergence: not ok, detached value, and no update."""
    short = ts.ScenarioTreeMPC.paper(ts.Mission.paper(0), horizon=6, theta=mpc.theta,
                                     sqp=SQPSettings(max_iter=1, kkt_tol=1e-12), fallback=None)
    with pytest.warns(ts.MPCSolveWarning):
        q = short.q_value(NEAR_OBSTACLE, torch.tensor([0.0, 4.0, 4.0], dtype=DT), warm_start=None)
    assert not q.ok and not q.value.requires_grad
    params = [p for p in mpc.theta.parameters() if p.requires_grad]
    before = [p.detach().clone() for p in params]
    upd = QLearningUpdate(torch.optim.SGD(params, lr=1.0))
    res = upd(20.0, q.value, 0.0, ok=q.ok)
    assert res.skipped == "solve_failed"
    assert all(torch.equal(p.detach(), b) for p, b in zip(params, before))


# ---------------------------------------------------------------------- exploration
@pytest.mark.parametrize("make", [
    lambda seed: GaussianExploration(LO, HI, [0.5, 2.0, 2.0], seed=seed),
    lambda seed: OrnsteinUhlenbeckExploration(LO, HI, [0.5, 2.0, 2.0], dt=0.5, time_constant=2.0, seed=seed),
], ids=["gaussian", "ou"])
def test_exploration_is_seeded_clipped_and_resumable(make):
    pi = torch.tensor([1.9, 0.1, 7.9], dtype=DT)  # near the bounds: clipping must act
    a, b, c = make(7), make(7), make(8)
    xa = torch.stack([a(pi) for _ in range(200)])
    xb = torch.stack([b(pi) for _ in range(200)])
    assert torch.equal(xa, xb)  # same seed, same bits
    assert not torch.equal(xa, torch.stack([c(pi) for _ in range(200)]))
    assert bool((xa >= LO).all() and (xa <= HI).all())
    assert bool((xa == HI).any() and (xa[:, 1] == 0.0).any())  # clipped at both kinds of bound
    assert bool((xa != pi).any(dim=0).all())  # every thruster explored
    state = a.state_dict()
    cont = torch.stack([a(pi) for _ in range(20)])
    d = make(123)
    d.load_state_dict(state)
    assert torch.equal(torch.stack([d(pi) for _ in range(20)]), cont)


def test_exploration_decays_to_its_floor():
    ex = GaussianExploration(LO, HI, 1.0, decay=0.5, sigma_min=0.1, seed=0)
    assert torch.equal(ex.sigma, torch.ones(3, dtype=DT))
    ex.noise()
    assert torch.allclose(ex.sigma, torch.full((3,), 0.5, dtype=DT))
    for _ in range(10):
        ex.noise()
    assert torch.allclose(ex.sigma, torch.full((3,), 0.1, dtype=DT))
    # the noise's size follows sigma: late draws are small
    mid = torch.tensor([0.0, 4.0, 4.0], dtype=DT)
    late = torch.stack([ex(mid) - mid for _ in range(2000)])
    assert 0.08 < float(late.std()) < 0.12


def test_ou_noise_is_correlated_and_unit_scaled():
    ex = OrnsteinUhlenbeckExploration(torch.full((1,), -1e9, dtype=DT), torch.full((1,), 1e9, dtype=DT), 1.0,
                                      dt=0.5, time_constant=5.0, seed=3)
    z = torch.stack([ex.noise() for _ in range(20000)])[:, 0]
    rho = math.exp(-0.5 / 5.0)
    lag1 = float(torch.corrcoef(torch.stack((z[:-1], z[1:])))[0, 1])
    assert abs(lag1 - rho) < 0.02 and abs(float(z.std()) - 1.0) < 0.1
    g = GaussianExploration(torch.full((1,), -1e9, dtype=DT), torch.full((1,), 1e9, dtype=DT), 1.0, seed=3)
    w = torch.stack([g.noise() for _ in range(20000)])[:, 0]
    assert abs(float(torch.corrcoef(torch.stack((w[:-1], w[1:])))[0, 1])) < 0.03


def test_exploration_rejects_bad_arguments():
    with pytest.raises(ValueError, match="decay"):
        GaussianExploration(LO, HI, 1.0, decay=1.5)
    with pytest.raises(ValueError, match="sigma"):
        GaussianExploration(LO, HI, [-1.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="time_constant"):
        OrnsteinUhlenbeckExploration(LO, HI, 1.0, dt=0.5, time_constant=0.0)
    with pytest.raises(ValueError, match="exploration"):
        GaussianExploration(LO, HI, 1.0).load_state_dict(NoExploration(LO, HI).state_dict())
    assert torch.equal(NoExploration(LO, HI)(torch.tensor([0.0, 1.0, 2.0], dtype=DT)),
                       torch.tensor([0.0, 1.0, 2.0], dtype=DT))
