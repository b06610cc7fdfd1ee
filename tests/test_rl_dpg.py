"""torchship.rl.dpg: the LSTD critic, the DPG estimate against the true gradient of J on a
linear-quadratic problem, the guarded optimiser step, checkpoints; and DPG behind the trainer."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torchship.rl import DPGUpdate, lstd_critic, policy_jacobian

DT = torch.float64


# ---------------------------------------------------------------------- the critic
def test_lstd_is_ridge_least_squares_without_bootstrap_and_recovers_consistent_data():
    g = torch.Generator().manual_seed(0)
    n, nt, nf = 200, 4, 3
    psi, phi = torch.randn(n, nt, generator=g, dtype=DT), torch.randn(n, nf, generator=g, dtype=DT)
    phi_next, cost = torch.randn(n, nf, generator=g, dtype=DT), torch.randn(n, generator=g, dtype=DT)
    # gamma -> 0 is no bootstrap: LSTD is ridge regression of c on f = [psi, phi]
    lam = 0.1
    w, v = lstd_critic(psi, phi, phi_next, cost, 1e-300, lam)
    F = torch.cat((psi, phi), 1)
    aug = torch.cat((F / math.sqrt(n), math.sqrt(lam) * torch.eye(nt + nf, dtype=DT)))
    rhs = torch.cat((cost / math.sqrt(n), torch.zeros(nt + nf, dtype=DT)))
    ref = torch.linalg.lstsq(aug, rhs).solution
    torch.testing.assert_close(torch.cat((w, v)), ref, rtol=1e-12, atol=1e-12)
    # Bellman-consistent data c = (f - gamma f')^T x*: LSTD returns x*, as least squares on
    # (f - gamma f') does
    gamma, x = 0.9, torch.randn(nt + nf, generator=g, dtype=DT)
    D = F - gamma * torch.cat((torch.zeros(n, nt, dtype=DT), phi_next), 1)
    c = D @ x
    w, v = lstd_critic(psi, phi, phi_next, c, gamma, 0.0)
    torch.testing.assert_close(torch.cat((w, v)), x, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(torch.cat((w, v)), torch.linalg.lstsq(D, c).solution, rtol=1e-10, atol=1e-10)


def test_lstd_lambda_one_regresses_the_observed_cost_to_go():
    """LSTD(1) over an episode that ends in the target set is (ridge) least squares of the
    discounted cost-to-go G_k on the features (Boyan's identity; exact for a value critic,
    psi = 0); on
    Bellman-consistent data every lambda has the same solution."""
    g = torch.Generator().manual_seed(1)
    n, nt, nf, gamma = 60, 2, 3, 0.95
    phi = torch.randn(n, nf, generator=g, dtype=DT)
    phi_next = torch.cat((phi[1:], torch.zeros(1, nf, dtype=DT)))  # the last transition is terminal
    cost = torch.randn(n, generator=g, dtype=DT)
    psi = torch.zeros(n, nt, dtype=DT)
    f = torch.cat((psi, phi), 1)
    z, Z = torch.zeros(nt + nf, dtype=DT), []
    for fk in f:
        z = gamma * z + fk
        Z.append(z)
    Z = torch.stack(Z)
    G = torch.stack([sum(gamma ** (j - k) * cost[j] for j in range(k, n)) for k in range(n)])
    rho = 1e-3  # psi = 0 leaves w to the ridge alone: w = 0, v = ridge regression of G on phi
    w, v = lstd_critic(psi, phi, phi_next, cost, gamma, rho, traces=Z)
    ridge_ls = torch.linalg.solve(phi.T @ phi / n + rho * torch.eye(nf, dtype=DT), phi.T @ G / n)
    torch.testing.assert_close(v, ridge_ls, rtol=1e-9, atol=1e-9)
    assert torch.equal(w, torch.zeros(nt, dtype=DT))
    # consistent data: lambda does not matter
    psi = torch.randn(n, nt, generator=g, dtype=DT)
    x = torch.randn(nt + nf, generator=g, dtype=DT)
    f = torch.cat((psi, phi), 1)
    c = (f - gamma * torch.cat((torch.zeros(n, nt, dtype=DT), phi_next), 1)) @ x
    z, Z = torch.zeros(nt + nf, dtype=DT), []
    for fk in f:
        z = gamma * 0.7 * z + fk
        Z.append(z)
    w, v = lstd_critic(psi, phi, phi_next, c, gamma, 0.0, traces=torch.stack(Z))
    torch.testing.assert_close(torch.cat((w, v)), x, rtol=1e-9, atol=1e-9)


def test_the_learner_keeps_the_trace_of_the_episode():
    """DPGUpdate(trace_decay=lambda) builds z_k = gamma lambda z_{k-1} + f_k within an episode,
    restarts it after an episode's end and after a transition left out."""
    theta = torch.tensor([0.5, -0.2], dtype=DT, requires_grad=True)
    dpg = _learner(theta, trace_decay=0.5, gamma=0.9, batch_episodes=5)
    data = _transitions(6)
    _feed(dpg, theta, data[:3])  # an episode of 3
    _feed(dpg, theta, data[3:], end=False, bad={1: "failed"})  # 1 kept, 1 left out, 1 kept
    f = [torch.cat((p, q)) for p, q in zip(dpg._psi, dpg._phi)]
    expect = [f[0], 0.45 * f[0] + f[1], 0.45 * (0.45 * f[0] + f[1]) + f[2], f[3], f[4]]
    for a, b in zip(dpg._z, expect):
        torch.testing.assert_close(a, b, rtol=1e-14, atol=1e-14)


# ---------------------------------------------------------------------- LQ: the gradient of J
class LQ:
    """x+ = A x + B u, cost x'Qx + u'Ru, discount gamma, u = -K x; x_0 ~ N(0, S0)."""

    A = np.array([[1.0, 0.2], [-0.1, 0.9]])
    B = np.array([[0.0], [0.5]])
    Q = np.diag([1.0, 0.5])
    R = np.array([[0.3]])
    S0 = np.array([[1.0, 0.3], [0.3, 0.5]])
    gamma = 0.9
    K = np.array([[0.4, 0.8]])

    def lyap(self, F: np.ndarray, W: np.ndarray, g: float) -> np.ndarray:
        """X = W + g F^T X F."""
        n = F.shape[0]
        return np.linalg.solve(np.eye(n * n) - g * np.kron(F.T, F.T), W.reshape(-1)).reshape(n, n)

    def J(self, K: np.ndarray) -> float:
        """E[sum_t gamma^t c_t] from x_0 ~ N(0, S0), exact (discrete Lyapunov)."""
        F = self.A - self.B @ K
        P = self.lyap(F, self.Q + K.T @ self.R @ K, self.gamma)
        return float(np.trace(P @ self.S0))

    def occupancy(self, K: np.ndarray) -> np.ndarray:
        """sum_t gamma^t E[x_t x_t^T] under u = -K x."""
        F = self.A - self.B @ K
        return self.lyap(F.T, self.S0, self.gamma)


def test_dpg_estimate_is_the_gradient_of_J_on_a_linear_quadratic_problem():
    """The compatible critic spans grad_a Q for a linear policy, and with antithetic exploration
    (a = pi +- sigma, one input) the advantage's quadratic part is a constant the baseline's
    constant absorbs, so LSTD (ridge 0) is exact.  With states whose sample second moment is the
    normalised discounted occupancy exactly, the estimate is (1 - gamma) grad J up to rounding:
    compared with central differences of the exact J(K)."""
    lq = LQ()
    K = torch.tensor(lq.K, dtype=DT, requires_grad=True)
    opt = torch.optim.SGD([K], lr=0.0)  # lr 0: only the estimate is wanted here
    dpg = DPGUpdate(opt, gamma=lq.gamma, ridge=0.0, batch_episodes=1)
    rng = np.random.default_rng(0)
    n = 200
    z = rng.standard_normal((n, 2))
    z -= z.mean(0)
    z = z @ np.linalg.inv(np.linalg.cholesky(z.T @ z / n)).T  # sample second moment exactly I
    Sigma = (1 - lq.gamma) * lq.occupancy(lq.K)
    states = z @ np.linalg.cholesky(Sigma).T
    A, B, Q, R = (torch.tensor(m, dtype=DT) for m in (lq.A, lq.B, lq.Q, lq.R))
    sigma = 0.3

    def phi(x: torch.Tensor) -> torch.Tensor:
        return torch.stack((torch.ones((), dtype=DT), x[0] ** 2, x[0] * x[1], x[1] ** 2))

    for i, x in enumerate(torch.tensor(states, dtype=DT)):
        pi = -(K @ x)
        jac = dpg.jacobian(pi)
        for e in (sigma, -sigma):
            a = pi.detach() + e
            cost = float(x @ Q @ x + a @ R @ a)
            x_next = A @ x + B @ a
            res = dpg(jac, a - pi.detach(), phi(x), cost, phi(x_next), end_episode=(i == n - 1 and e < 0))
    assert res.applied and dpg.counts["samples"] == 2 * n
    h = 1e-6
    fd = np.zeros_like(lq.K)
    for j in range(lq.K.size):
        d = np.zeros_like(lq.K)
        d.flat[j] = h
        fd.flat[j] = (lq.J(lq.K + d) - lq.J(lq.K - d)) / (2 * h)
    grad_J = torch.tensor(fd.reshape(-1), dtype=DT)
    np.testing.assert_allclose((dpg.estimate / (1 - lq.gamma)).numpy(), grad_J.numpy(), rtol=1e-6)
    # the step direction lowers J
    K_new = lq.K - 1e-3 * fd
    assert lq.J(K_new) < lq.J(lq.K)


# ---------------------------------------------------------------------- the step and its guards
def _learner(theta: torch.Tensor, lr: float = 0.1, **kwargs) -> DPGUpdate:
    return DPGUpdate(torch.optim.SGD([theta], lr=lr), **{"batch_episodes": 1, "ridge": 1e-3, **kwargs})


def _transitions(n: int, seed: int = 0, scale: float = 1.0) -> list[tuple[torch.Tensor, ...]]:
    """(s, e, cost) of a toy task: two states, one input, an advantage linear in e along s_0."""
    g = torch.Generator().manual_seed(seed)
    out = []
    for _ in range(n):
        s = torch.randn(2, generator=g, dtype=DT)
        e = 0.3 * torch.randn(1, generator=g, dtype=DT)
        out.append((s, e, scale * float(s @ s + 2.0 * e.sum() * s[0])))
    return out


def _feed(dpg: DPGUpdate, theta: torch.Tensor, data: list, end: bool = True, bad: dict | None = None) -> list:
    """Feed ``data`` with the policy pi = theta^T s; ``bad``: index -> "failed" (ok False) or
    "nan" (a NaN in the Jacobian)."""
    out = []
    for i, (s, e, cost) in enumerate(data):
        jac = dpg.jacobian((theta * s).sum().reshape(1))
        kind = (bad or {}).get(i)
        if kind == "nan":
            jac = jac.clone()
            jac[0, 0] = math.nan
        out.append(dpg(jac, e, torch.cat((torch.ones(1, dtype=DT), s ** 2)), cost, torch.ones(3, dtype=DT),
                       ok=kind != "failed", end_episode=end and i == len(data) - 1))
    return out


def test_the_optimiser_moves_theta_by_minus_lr_times_the_estimate_and_projects():
    theta = torch.tensor([0.5, -0.2], dtype=DT, requires_grad=True)
    dpg = _learner(theta, lr=0.1)
    before = theta.detach().clone()
    res = _feed(dpg, theta, _transitions(40))
    assert [r.applied for r in res] == [False] * 39 + [True]
    assert all(math.isnan(r.delta) for r in res)  # no critic before the first fit
    torch.testing.assert_close(theta.detach(), before - 0.1 * dpg.estimate, rtol=0, atol=1e-15)
    assert res[-1].grad_norm == pytest.approx(float(dpg.estimate.norm()))
    assert float(dpg.estimate[0]) > 0.5  # the cost rises with a along s_0: theta_0 goes down
    assert dpg.counts["applied"] == 1 and dpg.counts["samples"] == 40 and dpg.batch_size == 0
    # per-group clipping as in QLearningUpdate, then the projection
    clamp = lambda: theta.data.clamp_(min=0.0)  # noqa: E731
    dpg = _learner(theta, lr=10.0, project=clamp, max_grad_norm=0.01)
    before = theta.detach().clone()
    res = _feed(dpg, theta, _transitions(40, seed=1))
    assert res[-1].clipped and bool((theta >= 0).all())
    expected = (before - 10.0 * 0.01 * dpg.estimate / dpg.estimate.norm()).clamp(min=0.0)
    torch.testing.assert_close(theta.detach(), expected, rtol=0, atol=1e-15)
    # the next batch's transitions carry the fitted critic's TD error
    assert all(math.isfinite(r.delta) for r in _feed(dpg, theta, _transitions(5, seed=2), end=False))


def test_batch_steps_and_batch_episodes_decide_when_theta_moves():
    theta = torch.tensor([0.5, -0.2], dtype=DT, requires_grad=True)
    dpg = _learner(theta, batch_steps=15, batch_episodes=3)
    res = _feed(dpg, theta, _transitions(40), end=True)
    assert [i for i, r in enumerate(res) if r.applied] == [14, 29]  # every 15; the episode end is 1 of 3
    assert dpg.batch_size == 10


def test_failed_solves_and_nan_are_left_out_and_counted():
    data = _transitions(40)
    ref = torch.tensor([0.5, -0.2], dtype=DT, requires_grad=True)
    _feed(_learner(ref), ref, [d for i, d in enumerate(data) if i not in (3, 7)])
    theta = torch.tensor([0.5, -0.2], dtype=DT, requires_grad=True)
    dpg = _learner(theta)
    res = _feed(dpg, theta, data, bad={3: "failed", 7: "nan"})
    assert res[3].skipped == "solve_failed" and res[7].skipped == "nonfinite_sample" and res[-1].applied
    assert math.isnan(res[3].delta) and dpg.counts["solve_failed"] == 1 and dpg.counts["nonfinite_sample"] == 1
    assert dpg.counts["samples"] == 38 and dpg.counts["applied"] == 1
    assert torch.equal(theta, ref)  # the same step as from the 38 good transitions alone
    # no gradient path: counted, nothing added
    assert policy_jacobian(torch.ones(3, dtype=DT), [theta]) is None
    r = dpg(None, torch.zeros(1, dtype=DT), torch.ones(3, dtype=DT), 1.0, torch.ones(3, dtype=DT))
    assert r.skipped == "no_gradient" and dpg.batch_size == 0 and dpg.counts["no_gradient"] == 1


@pytest.mark.parametrize("case", ["too_few_samples", "nonfinite_estimate", "nonfinite_theta"])
def test_a_bad_update_changes_nothing(case):
    theta = torch.tensor([0.5, -0.2], dtype=DT, requires_grad=True)
    opt = torch.optim.SGD([theta], lr=1e308 if case == "nonfinite_theta" else 0.1, momentum=0.5)
    dpg = DPGUpdate(opt, ridge=0.0 if case == "nonfinite_estimate" else 1e-3, min_samples=20)
    data = _transitions(10 if case == "too_few_samples" else 40, scale=1e3 if case == "nonfinite_theta" else 1.0)
    if case == "nonfinite_estimate":  # all-zero exploration and features: a singular LSTD matrix
        data = [(s, torch.zeros(1, dtype=DT), c) for s, _, c in data]
        res = [dpg(dpg.jacobian((theta * s).sum().reshape(1)), e, torch.zeros(3, dtype=DT), c, torch.zeros(3, dtype=DT),
                   end_episode=i == len(data) - 1) for i, (s, e, c) in enumerate(data)]
    else:
        res = _feed(dpg, theta, data)
    assert not res[-1].applied and res[-1].skipped == case and dpg.counts[case] == 1
    assert theta.detach().tolist() == [0.5, -0.2] and opt.state_dict()["state"] == {}
    assert dpg.counts["applied"] == 0 and dpg.batch_size == 0


def test_state_dict_round_trip_continues_bit_identically():
    def run(split: bool):
        theta = torch.tensor([0.5, -0.2], dtype=DT, requires_grad=True)
        opt = torch.optim.Adam([theta], lr=0.05)
        dpg = DPGUpdate(opt, ridge=1e-3, batch_steps=25)
        _feed(dpg, theta, _transitions(40), end=False)  # one update, 15 in the batch
        if split:
            state, opt_state = dpg.state_dict(), opt.state_dict()
            theta_state = theta.detach().clone()
            theta = theta_state.clone().requires_grad_()
            opt = torch.optim.Adam([theta], lr=0.05)
            opt.load_state_dict(opt_state)
            dpg = DPGUpdate(opt, ridge=1e-3, batch_steps=25)
            dpg.load_state_dict(state)
            assert dpg.batch_size == 15
        res = _feed(dpg, theta, _transitions(40, seed=1))
        return theta.detach(), [r.delta for r in res], dpg.counts

    a, b = run(False), run(True)
    assert torch.equal(a[0], b[0]) and a[1] == b[1] and a[2] == b[2]
    with pytest.raises(ValueError, match="counts"):
        DPGUpdate(torch.optim.SGD([torch.zeros(1, requires_grad=True)], lr=1.0)).load_state_dict({"counts": {}})


def test_bad_arguments_name_the_argument():
    opt = torch.optim.SGD([torch.zeros(1, requires_grad=True)], lr=1.0)
    for kw, name in (({"gamma": 0.0}, "gamma"), ({"ridge": -1.0}, "ridge"), ({"batch_episodes": 0}, "batch_episodes"),
                     ({"batch_steps": 0}, "batch_steps"), ({"min_samples": 0}, "min_samples"),
                     ({"trace_decay": 1.5}, "trace_decay"),
                     ({"max_grad_norm": 0.0}, "max_grad_norm")):
        with pytest.raises(ValueError, match=name):
            DPGUpdate(opt, **kw)


# ---------------------------------------------------------------------- behind the trainer
def test_dpg_trainer_solves_v_once_per_step_and_updates_at_the_end_of_the_learning_phase():
    from test_trainer import make_trainer, mission

    # theta^h = 3: the tightened obstacle 1 is active from the start, so d pi / d theta^h != 0
    trainer = make_trainer([mission(time_limit=3.0)], lr=1e-3, theta_h=3.0,
                           learner=lambda opt, mpc: DPGUpdate(opt, project=mpc.theta.project_, max_grad_norm=50.0,
                                                              ridge=1e-6, min_samples=2))
    theta0 = trainer.mpc.theta.theta_h.detach().clone()
    (rec,) = trainer.train()
    assert rec.solves == {"value": rec.num_steps + 1, "q": 0, "terminal": 0}  # no Q solves
    assert [s.solves for s in rec.steps] == [2] + [1] * (rec.num_steps - 1)
    assert all(s.q_status == "" and s.phase == "learn" for s in rec.steps)
    # one update at the mission's end (batch_episodes = 1), from every converged transition
    u = rec.updates
    assert u["applied"] == 1 and u["samples"] + u["solve_failed"] == rec.num_steps
    assert [s.update_applied for s in rec.steps] == [False] * (rec.num_steps - 1) + [True]
    assert math.isfinite(rec.steps[-1].grad_norm) and all(math.isnan(s.grad_norm) for s in rec.steps[:-1])
    assert all(math.isnan(s.delta) for s in rec.steps)  # no critic before the first fit
    th = trainer.mpc.theta.theta_h.detach()
    assert not torch.equal(th, theta0) and rec.steps[-1].theta_h == th.tolist() != rec.steps[-2].theta_h
    # the step is -lr * the estimate, projected (theta^h >= 0)
    est = trainer.update.estimate[: theta0.numel()].reshape(theta0.shape)
    torch.testing.assert_close(th, (theta0 - 1e-3 * est).clamp(min=0.0), rtol=0, atol=1e-15)
    assert any(s.action != s.policy_action for s in rec.steps)  # exploration acted


def test_method_and_dpg_options_are_checked():
    from test_trainer import make_trainer, mission

    from trainers.config import ConfigError, validate_config

    methods = r"trainer\.method: must be one of \['q', 'lstdq', 'dpg', 'spsa', 'pathwise'\]"
    with pytest.raises(ConfigError, match=methods):
        validate_config({"trainer": {"method": "sarsa"}})
    with pytest.raises(ValueError, match="dpg_features"):
        make_trainer([mission()], dpg_features=["speed"])
    with pytest.raises(ConfigError, match=r"trainer\.dpg\.ridge: must be a number >= 0"):
        validate_config({"trainer": {"dpg": {"ridge": -1.0}}})
    with pytest.raises(ConfigError, match=methods):
        validate_config({"trainer": {"method": "pg"}})


@pytest.mark.slow
def test_a_dpg_run_moves_theta_and_resumes_bit_identically(tmp_path, monkeypatch):
    """torchship-train with trainer.method: dpg, quick.yaml-sized (horizon 8, 12 s missions),
    an update every 15 transitions, so that the checkpoint after mission 1 holds a part-filled
    batch; a crash in mission 2 and the resume give the uninterrupted run's every number."""
    from test_trainer import resume_after_crash_matches

    from trainers.config import validate_config
    from trainers.run import run_experiment
    from trainers.run_folder import RunFolder

    cfg = validate_config({
        "missions": 2, "mission": {"time_limit": 12.0}, "mpc": {"horizon": 8},
        "theta": {"theta_h": 3.0, "learn": ["theta_h"]},
        "optimizer": {"name": "sgd", "lr": {"theta_h": 1e-3}, "schedule": {"kind": "constant", "gamma": 1.0}},
        "exploration": {"kind": "gaussian"},
        "trainer": {"method": "dpg", "dpg": {"batch_missions": 5, "batch_steps": 15}},
        "evaluation": {"missions": 1, "workers": 1},
    })
    ref = run_experiment(cfg, tmp_path / "ref", progress=False, figures=False)
    assert ref["solves"]["q"] == 0 and ref["updates"]["applied"] >= 2 and ref["updates"]["samples"] >= 30
    assert 0.99 <= ref["solves_per_learning_step"] < 1.2  # one V solve per step (+ re-solves after updates)
    assert ref["theta_h_final"] != ref["theta_h_initial"]
    ckpt = RunFolder(tmp_path / "ref").load_checkpoint(RunFolder(tmp_path / "ref").checkpoint_path(1))
    assert len(ckpt["update"]["batch"]["psi"]) > 0  # mission 1 ended with a part-filled batch

    resume_after_crash_matches(cfg, tmp_path / "ref", tmp_path / "crashed", monkeypatch, step=3)
