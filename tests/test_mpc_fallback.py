"""The MPC's fallback chain: the NLP solved by IPOPT (torchship.mpc.ipopt) where the SQP stops,
its point verified by the SQP's KKT test and differentiated like the SQP's own."""

import math
import warnings

import numpy as np
import pytest
import torch
from test_mpc import NEAR_OBSTACLE, START, _converged_value, _flat_params, central_difference, make_mpc

import torchship as ts
from torchship.mpc import MPCSolveWarning, SQPSettings
from torchship.mpc.ipopt import IpoptNLP, theta_vector, verify_model

DT = torch.float64


def forced_fallback(**kwargs) -> ts.ScenarioTreeMPC:
    """An MPC whose SQP stops after two iterations: every cold solve needs the fallback."""
    mpc = make_mpc(horizon=8, **kwargs)
    mpc.settings = SQPSettings(kkt_tol=1e-10, max_iter=2)
    return mpc


def test_fallback_converges_where_the_sqp_stops_and_says_so():
    ref = make_mpc(horizon=8).value(NEAR_OBSTACLE, warm_start=None)
    assert ref.status == "converged" and ref.solver == "sqp"
    mpc = forced_fallback()
    sol = mpc.value(NEAR_OBSTACLE, warm_start=None)
    assert sol.status == "converged" and sol.solver == "ipopt" and sol.kkt_residual <= 1e-10
    assert sol.stats.fallback and sol.stats.fallback_time > 0 and sol.stats.fallback_iterations >= 1
    # IPOPT's primal-dual point, mapped into the SQP's layout and signs, passes the SQP's KKT
    # test as it is: the SQP's 2 iterations, no polishing step (a sign or layout error in
    # IpoptNLP.to_result would need Newton steps to repair, or fail)
    assert sol.iterations == 2
    # the same local optimum as the SQP's own, to the tolerance
    v, v_ref = float(sol.value.detach()), float(ref.value.detach())
    assert abs(v - v_ref) <= 1e-9 * abs(v_ref)
    assert torch.allclose(sol.states, ref.states, atol=1e-6)
    # a converged fallback is a warm start like any other: the next solve needs no fallback
    again = mpc.value(NEAR_OBSTACLE)
    assert again.status == "converged" and again.solver == "sqp" and again.iterations == 0


def test_fallback_with_fixed_action_and_disturbance():
    """Q(s, a) and the additive model disturbance go through the fallback too."""
    a = torch.tensor([0.3, 0.2, 1.2], dtype=DT)
    d = torch.tensor([0.01, -0.02, 0.0, 0.0, 0.0, 0.0], dtype=DT)
    ref = make_mpc(horizon=8).q_value(NEAR_OBSTACLE, a, warm_start=None, disturbance=d)
    sol = forced_fallback().q_value(NEAR_OBSTACLE, a, warm_start=None, disturbance=d)
    assert ref.solver == "sqp" and sol.solver == "ipopt" and sol.status == "converged"
    assert sol.iterations == 2  # IPOPT's point passes the SQP's KKT test unpolished (u_0 = a, d)
    assert torch.equal(sol.action, a)
    assert abs(float(sol.value.detach()) - float(ref.value.detach())) <= 1e-9 * abs(float(ref.value.detach()))


def test_value_gradient_at_a_fallback_solution_matches_finite_differences():
    mpc = forced_fallback()
    solve = lambda: mpc.value(NEAR_OBSTACLE, warm_start=None)  # noqa: E731
    sol = solve()
    assert sol.solver == "ipopt"
    params = _flat_params(mpc)
    grads = torch.autograd.grad(sol.value, params, allow_unused=True)
    checked = 0
    for p, g in zip(params, grads):
        g = torch.zeros_like(p) if g is None else g
        for idx in range(0, p.numel(), 1 if p.numel() <= 6 else 6):
            base = p.detach().reshape(-1)[idx].item()
            h = 1e-3 * max(abs(base), 1e-2)
            if base - 2 * h < 0:
                continue
            fd = central_difference(_converged_value(solve), p, idx, h)
            an = float(g.reshape(-1)[idx])
            assert abs(an - fd) <= 1e-6 * max(abs(fd), 1.0), (p.shape, idx, an, fd)
            checked += 1
    assert checked >= 10


def test_policy_sensitivity_at_a_fallback_solution_matches_finite_differences():
    mpc = forced_fallback()
    probe = torch.tensor([1.0, -2.0, 3.0], dtype=DT)
    sol = mpc.value(NEAR_OBSTACLE, warm_start=None)
    assert sol.solver == "ipopt" and sol.action.requires_grad
    p = mpc.theta.theta_h
    (g,) = torch.autograd.grad((sol.action * probe).sum(), [p])
    for idx in range(p.numel()):
        fd = central_difference(_converged_value(lambda: mpc.value(NEAR_OBSTACLE, warm_start=None),
                                                 of=lambda s: (s.action * probe).sum()), p, idx, 1e-4)
        assert abs(float(g.reshape(-1)[idx]) - fd) <= 1e-6 * max(abs(fd), 1.0), (idx, float(g.reshape(-1)[idx]), fd)


def test_when_the_fallback_fails_too_the_sqp_status_stands_and_no_gradient_flows(monkeypatch):
    mpc = forced_fallback()
    # an IPOPT that cannot converge either
    weak = IpoptNLP(mpc.nlp, mpc.theta.terminal_cost, max_iter=1)
    monkeypatch.setattr(IpoptNLP, "shared", classmethod(lambda cls, *args, **kw: weak))
    with pytest.warns(MPCSolveWarning, match="max_iter"):
        sol = mpc.value(START, warm_start=None)
    assert sol.status == "max_iter" and sol.solver == "sqp" and not sol.value.requires_grad
    assert sol.stats.fallback_iterations >= 1


def test_fallback_bad_input_and_unsupported_terminal_cost():
    with pytest.raises(ValueError, match="fallback"):
        make_mpc(horizon=4, fallback="snopt")
    net = torch.nn.Sequential(torch.nn.Linear(6, 4, dtype=DT), torch.nn.Tanh(), torch.nn.Linear(4, 1, dtype=DT))
    mpc = make_mpc(horizon=4, theta_kwargs={"terminal_cost": ts.NeuralTerminalCost(net)})
    mpc.settings = SQPSettings(kkt_tol=1e-10, max_iter=1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", MPCSolveWarning)
        sol = mpc.value(START, warm_start=None)
    assert sol.status == "max_iter" and sol.solver == "sqp" and not sol.stats.fallback


def _approach(mission, offset: float, speed: float) -> torch.Tensor:
    """``offset`` m outside obstacle 1's largest semi-axis, on the line from the start to its
    centre, heading at it."""
    ob = mission.obstacles[0]
    c, R = ob.center.numpy(), float(ob.inflated_radii.max())
    d = (c - mission.start.numpy()[:2]) / np.linalg.norm(c - mission.start.numpy()[:2])
    p = c - d * (R + offset)
    return torch.tensor([p[0], p[1], math.atan2(d[1], d[0]), speed, 0.0, 0.0], dtype=DT)


@pytest.mark.slow
@pytest.mark.parametrize("offset", [1.0, 1.5, 2.0])
def test_hard_cold_states_converge_and_satisfy_the_nlp(offset):
    """The paper's MPC, cold, 1-2 m outside obstacle 1 heading in at 0.8 m/s (where the SQP
    alone once ran into its iteration limit): a KKT point of the nonlinear problem, whichever
    solver found it (it may be another local optimum than IPOPT's)."""
    mission = ts.Mission.paper(0)
    mpc = ts.ScenarioTreeMPC.paper(mission)
    s = _approach(mission, offset, 0.8)
    sol = mpc.value(s, warm_start=None)
    assert sol.status == "converged" and sol.kkt_residual <= mpc.settings.kkt_tol
    for k, branch in enumerate(mpc.tree.branches):
        nxt = mpc.vessel.step(sol.states[k, :-1], sol.inputs[k], mpc.dt, failed=branch.failed)
        assert (nxt - sol.states[k, 1:]).abs().max() < 1e-6
    # a state IPOPT converges at too (from the same cold start)
    assert IpoptNLP(mpc.nlp, mpc.theta.terminal_cost).solve(s.numpy(), theta_vector(mpc.theta)).success


def test_mpcs_of_one_nlp_share_one_ipopt_solver():
    """An IPOPT solver's derivative functions take ~60 MB: MPCs of the same structure (a
    clone, the terminal controller) share one, another structure gets its own."""
    a = ts.ScenarioTreeMPC.paper(ts.Mission.paper(0), horizon=4)
    b = ts.ScenarioTreeMPC.paper(ts.Mission.paper(3), horizon=4)  # same geometry, other current
    c = ts.ScenarioTreeMPC.paper(ts.Mission.random(1), horizon=4)
    first = IpoptNLP.shared(a.nlp, a.theta.terminal_cost, max_iter=500)
    assert IpoptNLP.shared(b.nlp, b.theta.terminal_cost, max_iter=500) is first
    assert IpoptNLP.shared(c.nlp, c.theta.terminal_cost, max_iter=500) is not first
    assert IpoptNLP.shared(a.nlp, a.theta.terminal_cost, max_iter=50) is not first


def test_casadi_model_equals_the_vessel_model():
    """The IPOPT NLP's RK4 step (CasADi SX from the model's own force code) against
    CyberShip2.step at random states, thrusts and failures (verify_model raises above 1e-12)."""
    mpc = make_mpc(horizon=4)
    diffs = verify_model(mpc.vessel, mpc.dt)
    assert diffs["step_max_abs_diff"] <= 1e-12 and diffs["dynamics_max_abs_diff"] <= 1e-12


def test_ipopt_theta_gradient_equals_the_envelope_gradient():
    """IpoptNLP.gradient (d/dtheta of CasADi's Lagrangian at IPOPT's point) against the MPC's
    envelope gradient at the same optimum."""
    from torchship.mpc.ipopt import torch_grad_vector

    mpc = make_mpc(horizon=8)
    sol = mpc.value(NEAR_OBSTACLE, warm_start=None)
    named = dict(mpc.theta.named_parameters())
    grads = torch.autograd.grad(sol.value, [named[k] for k in named if named[k].requires_grad], allow_unused=True)
    ours = torch_grad_vector(mpc.theta, {k: g for k, g in zip([k for k in named if named[k].requires_grad], grads)
                                         if g is not None})
    nlp = IpoptNLP(mpc.nlp, mpc.theta.terminal_cost)
    ip = nlp.solve(NEAR_OBSTACLE.numpy(), theta_vector(mpc.theta))
    assert ip.success and abs(ip.value - float(sol.value.detach())) <= 1e-8 * abs(ip.value)
    g_ip = nlp.gradient(ip)
    learn = np.flatnonzero(ours != 0.0)  # the learnable parts (the others have no gradient here)
    assert learn.size >= 10
    assert np.allclose(ours[learn], g_ip[learn], rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("max_iter", [1, 6])
def test_the_fallback_starts_from_the_sqp_iterate_only_near_a_kkt_point(monkeypatch, max_iter):
    """IPOPT starts from the SQP's last iterate when its KKT residual is <= 0.1, else cold (the
    rollout guess): far from a KKT point the iterate cost IPOPT more iterations than the cold
    start (measured)."""
    starts, residuals = [], []
    solve, run = IpoptNLP.solve, ts.mpc.policy.run_sqp

    def recording_solve(self, *args, guess=None, **kw):
        starts.append("iterate" if guess is not None else "cold")
        return solve(self, *args, guess=guess, **kw)

    def recording_run(problem, init, s, a, settings):
        res = run(problem, init, s, a, settings)
        residuals.append(res.kkt_residual)
        return res

    monkeypatch.setattr(IpoptNLP, "solve", recording_solve)
    monkeypatch.setattr(ts.mpc.policy, "run_sqp", recording_run)
    mpc = forced_fallback()
    mpc.settings = SQPSettings(kkt_tol=1e-10, max_iter=max_iter)
    sol = mpc.value(NEAR_OBSTACLE, warm_start=None)
    assert sol.status == "converged" and sol.solver == "ipopt"
    failed = residuals[0]
    assert failed > 1e-10
    # one iteration from the cold start is far from the optimum (0.41), six are near it (0.004)
    assert (failed > 0.1) == (max_iter == 1)
    assert starts[0] == ("iterate" if failed <= 0.1 else "cold")


def test_a_diverging_sqp_stops_early_with_its_status(monkeypatch):
    """SQPSettings.diverge_factor: the SQP stops ("diverged") once the KKT residual exceeds that
    multiple of the starting point's; the fallback then solves the NLP."""
    from torchship.mpc import sqp

    calls = []
    kkt = sqp.SQPProblem.kkt_residual

    def growing(self, *args, **kw):  # the true residual, inflated 100x per iteration
        calls.append(None)
        return kkt(self, *args, **kw) * 100.0 ** len(calls)

    monkeypatch.setattr(sqp.SQPProblem, "kkt_residual", growing)
    mpc = make_mpc(horizon=8)
    mpc.settings = SQPSettings(diverge_factor=1e3)
    mpc.fallback = None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", MPCSolveWarning)
        sol = mpc.value(NEAR_OBSTACLE, warm_start=None)
    assert sol.status == "diverged"
    assert len(calls) <= 8  # stopped within a few iterations, not at stall_iter or max_iter
    with pytest.raises(ValueError, match="diverge_factor"):
        SQPSettings(diverge_factor=1.0)


def _stopping_after_one_iteration(monkeypatch, warm: bool) -> list[None]:
    """The solve policy's SQP runs from a warm (``warm``) or a cold start stop after one
    iteration, not converged; returns a list that grows by one at every other run."""
    from dataclasses import replace

    from torchship.mpc import policy

    real, others = policy.run_sqp, []

    def run(problem, init, x0, a, settings):
        if (init.duals is not None) == warm:
            settings = replace(settings, max_iter=1, kkt_tol=1e-12)
        else:
            others.append(None)
        return real(problem, init, x0, a, settings)

    monkeypatch.setattr(policy, "run_sqp", run)
    return others


def _no_ipopt(monkeypatch) -> None:
    monkeypatch.setattr(IpoptNLP, "solve", lambda *a, **kw: pytest.fail("IPOPT was called"))


def test_a_failed_warm_start_is_retried_cold_before_ipopt(monkeypatch):
    """A warm-started SQP that stops (here: forced to one iteration) is run again from the cold
    start; its converged point is the cold solve's, with no IPOPT call, and the solution says
    so (``cold_retry``, the warm run's iterations)."""
    mpc = make_mpc(horizon=8)
    first = mpc.value(START, warm_start=None)
    cold = make_mpc(horizon=8).value(NEAR_OBSTACLE, warm_start=None)
    assert first.status == cold.status == "converged"
    _stopping_after_one_iteration(monkeypatch, warm=True)
    _no_ipopt(monkeypatch)
    sol = mpc.value(NEAR_OBSTACLE, warm_start=first)
    assert sol.status == "converged" and sol.solver == "sqp"
    assert sol.stats.cold_retry and sol.stats.warm_iterations == 1
    assert sol.iterations == cold.iterations
    torch.testing.assert_close(sol.states, cold.states.detach(), rtol=0, atol=0)
    assert sol.value.item() == cold.value.item()


def test_a_cold_retry_is_not_solved_cold_again_by_the_stall_restart(monkeypatch):
    """restart_progress re-solves a stalled warm plan from the cold start; when the warm start
    failed and its cold retry converged, the plan already is that cold solve: one cold SQP run,
    not two."""
    mpc = make_mpc(horizon=8, restart_progress=15.0)  # 33 m from the target: every plan "stalls"
    first = mpc.value(START, warm_start=None)
    cold_runs = _stopping_after_one_iteration(monkeypatch, warm=True)
    sol = mpc.value(NEAR_OBSTACLE, warm_start=first)
    assert sol.status == "converged" and sol.stats.cold_retry_taken
    assert not sol.stats.restart and len(cold_runs) == 1


def test_the_stall_restarts_cold_solve_does_not_fall_back_to_ipopt(monkeypatch):
    """restart_progress: the cold solve that looks for a lower optimum than a converged warm
    plan is the SQP's alone; when it does not converge, the warm plan is kept, IPOPT is not
    called, and the solve is the converged warm one."""
    mpc = make_mpc(horizon=8, restart_progress=15.0)  # 33 m from the target: every plan "stalls"
    first = mpc.value(START, warm_start=None)
    _stopping_after_one_iteration(monkeypatch, warm=False)  # the restart's cold start
    _no_ipopt(monkeypatch)
    sol = mpc.value(NEAR_OBSTACLE, warm_start=first)
    assert sol.status == "converged" and sol.solver == "sqp"
    assert sol.stats.restart and not sol.stats.restart_taken
    assert sol.stats.restart_iterations == 1
