"""ScenarioTreeMPC: the converged SQP against the NLP (eq. MPC), value gradients by finite differences."""

import dataclasses
import math
import warnings

import numpy as np
import pytest
import torch

import torchship as ts
from torchship.mpc import MPCSolveError, MPCSolveWarning, SQPSettings

DT = torch.float64


def make_mpc(horizon: int = 8, learn=("theta_h", "state_weights", "input_weights", "terminal", "omega", "omega_f"),
             theta_kwargs=None, **kwargs) -> ts.ScenarioTreeMPC:
    mission = ts.Mission.paper(0)
    sqp = SQPSettings(kkt_tol=1e-10, max_iter=200)
    return ts.ScenarioTreeMPC.paper(mission, horizon=horizon, sqp=sqp, qp_tol=1e-12,
                                    theta_kwargs={"learn": learn, "theta_h": 0.3, **(theta_kwargs or {})}, **kwargs)


# the terminal cost with its distance term (the experiment's), next to the pure quadratic
DISTANCE = {"terminal_distance_weights": (2.0, 0.2, 0.3), "terminal_smoothing": 1.5}


# 3 m south-west of obstacle 1, heading at it: the tightened constraint is strictly active
# (0 < mu < omega, no slack) -- the value is smooth there, so finite differences apply
NEAR_OBSTACLE = torch.tensor([7.0, 3.0, 0.1, 0.8, 0.0, 0.0], dtype=DT)
START = torch.tensor([0.0, 0.0, 0.245, 0.3, 0.0, 0.0], dtype=DT)
# faster and closer: obstacle constraints strictly active and input bounds active (both sides)
FAST = torch.tensor([6.5, 3.5, 0.1, 1.3, 0.0, 0.0], dtype=DT)


@pytest.fixture(scope="module")
def mpc():
    return make_mpc()


@pytest.fixture(scope="module", params=["quadratic V^f", "distance V^f", "quadratic V^f, PIQP"])
def any_mpc(request, mpc):
    """The default MPC (the Riccati QP solver), the experiment's terminal cost, and the sparse
    QP path (PIQP through the cvxpy-compiled data, the solver of trees with N_r >= 2)."""
    if request.param == "quadratic V^f":
        return mpc
    if request.param == "distance V^f":
        return make_mpc(theta_kwargs=DISTANCE)
    return make_mpc(solver="piqp")


def test_solution_satisfies_the_nlp(mpc):
    sol = mpc.value(NEAR_OBSTACLE, warm_start=None)
    assert sol.status == "converged" and sol.kkt_residual <= 1e-10
    M, N = mpc.tree.num_scenarios, mpc.tree.horizon
    assert sol.states.shape == (M, N + 1, 6) and sol.inputs.shape == (M, N, 3)
    # non-anticipativity: every scenario applies the same first input
    assert torch.equal(sol.inputs[0, 0], sol.inputs[1, 0]) and torch.equal(sol.inputs[0, 0], sol.inputs[2, 0])
    # each scenario follows the nonlinear dynamics of its branch model
    for k, branch in enumerate(mpc.tree.branches):
        nxt = mpc.vessel.step(sol.states[k, :-1], sol.inputs[k], mpc.dt, failed=branch.failed)
        assert (nxt - sol.states[k, 1:]).abs().max() < 1e-8
    assert torch.equal(sol.states[:, 0], NEAR_OBSTACLE.expand(M, 6))
    # tightened obstacle constraints hold up to the slacks, which are >= 0
    h = mpc.obstacle_h(sol.states[..., :2])
    assert (h + mpc.theta.theta_h[:, None, :] - sol.slacks).max() < 1e-8
    assert sol.slacks.min() >= -1e-9
    # inputs within bounds
    assert (sol.inputs >= mpc.vessel.a_min - 1e-9).all() and (sol.inputs <= mpc.vessel.a_max + 1e-9).all()
    # the obstacle constraint is active somewhere here (so the gradient test below covers it)
    assert sol.duals["obstacles"].max() > 1e-6


def test_q_of_policy_equals_v_and_q_is_larger_elsewhere(mpc):
    v = mpc.value(START, warm_start=None)
    q = mpc.q_value(START, v.action.detach())
    assert q.status == "converged"
    assert abs(float(q.value.detach()) - float(v.value.detach())) <= 1e-7 * abs(float(v.value.detach()))
    other = torch.tensor([0.0, 2.0, 6.0], dtype=DT)
    q2 = mpc.q_value(START, other)
    assert float(q2.value.detach()) > float(v.value.detach()) + 1e-6
    assert torch.allclose(q2.action, other)


def test_warm_and_cold_start_reach_the_same_optimum(mpc):
    cold = mpc.value(START, warm_start=None)
    nxt = mpc.vessel.step(START, cold.action.detach(), mpc.dt)
    warm = mpc.value(nxt)  # warm-started from the shifted previous solution
    cold2 = mpc.value(nxt, warm_start=None)
    assert warm.status == cold2.status == "converged"
    assert abs(float(warm.value.detach()) - float(cold2.value.detach())) <= 1e-8 * abs(float(cold2.value.detach()))
    assert (warm.states - cold2.states).abs().max() < 1e-6


def central_difference(f, p, idx, h):
    """Fourth-order central difference of the scalar f() in entry idx of parameter p.

    f must solve and assert convergence itself; p is restored afterwards.
    """
    base = p.detach().reshape(-1)[idx].item()
    values = {}
    for k in (-2, -1, 1, 2):
        with torch.no_grad():
            p.view(-1)[idx] = base + k * h
        values[k] = f()
    with torch.no_grad():
        p.view(-1)[idx] = base
    return (8 * (values[1] - values[-1]) - (values[2] - values[-2])) / (12 * h)


def _converged_value(solve, of=lambda sol: sol.value):
    def f():
        sol = solve()
        assert sol.status == "converged"
        return float(of(sol).detach())

    return f


def test_warm_start_from_a_solution_carries_the_multipliers(mpc):
    sol = mpc.value(NEAR_OBSTACLE, warm_start=None)
    again = mpc.value(NEAR_OBSTACLE, warm_start=sol)  # a converged primal-dual pair: no QP needed
    assert again.status == "converged" and again.iterations == 0
    assert torch.equal(again.states, sol.states)
    with pytest.raises(ValueError, match="warm_start"):
        mpc.value(NEAR_OBSTACLE, warm_start="sometimes")


def _flat_params(mpc):
    return [p for p in mpc.parameters() if p.requires_grad]


@pytest.mark.parametrize(
    "state,action",
    [(START, None), (NEAR_OBSTACLE, None), (FAST, None), (NEAR_OBSTACLE, (0.3, 0.2, 1.2))],
    ids=["V start", "V obstacle active", "V obstacle and input bounds active", "Q obstacle active"],
)
def test_value_gradient_matches_finite_differences(any_mpc, state, action):
    """Envelope theorem: d value / d theta == central finite differences of the optimal value."""
    mpc = any_mpc
    def solve(warm="auto" if action is None else None):
        # V: perturbed problems start from the nominal optimum (same state, no shift); Q starts
        # cold (u_0 = a gives multipliers ~1e2 for which a warm start can stall at ~1e-9)
        if action is None:
            return mpc.value(state, warm_start=warm)
        return mpc.q_value(state, torch.tensor(action, dtype=DT), warm_start=warm)

    sol = solve(None)
    assert sol.status == "converged"
    # the perturbed solves polish two SQP steps past the tolerance: a solve stopped just
    # below kkt_tol = 1e-10 carries ~1e-6 of noise into a 0.1 % difference (measured)
    nominal = mpc.settings
    # the case covers what it claims: active obstacle constraints and (for Q) active input bounds
    mu = sol.duals["obstacles"]
    if state is not START:
        assert ((mu > 1e-3) & (mu < mpc.theta.omega.max() - 1e-3)).any()
    if state is FAST:
        assert sol.duals["input_upper"].max() > 1e-3 and sol.duals["input_lower"].max() > 1e-3
    try:
        mpc.settings = dataclasses.replace(nominal, min_iter=2)
        params = _flat_params(mpc)
        grads = torch.autograd.grad(sol.value, params, allow_unused=True)
        checked = 0
        for p, g in zip(params, grads):
            g = torch.zeros_like(p) if g is None else g
            for idx in range(0, p.numel(), 1 if p.numel() <= 6 else 4):  # every entry of small tensors
                base = p.detach().reshape(-1)[idx].item()
                # a step of 0.1 % of the parameter (weights are ~1e-3, slack weights ~1e3) and a
                # fourth-order central stencil: truncation stays far below the 1e-6 tolerance
                h = 1e-3 * max(abs(base), 1e-2)
                if base - 2 * h < 0:  # stay inside the feasible set of theta
                    continue
                fd = central_difference(_converged_value(solve), p, idx, h)
                an = float(g.reshape(-1)[idx])
                assert abs(an - fd) <= 1e-6 * max(abs(fd), 1.0), (p.shape, idx, an, fd)
                checked += 1
    finally:
        mpc.settings = nominal
    assert checked >= 14


def test_neural_terminal_cost_gradient():
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(6, 8), torch.nn.Tanh(), torch.nn.Linear(8, 1)).to(DT)
    mission = ts.Mission.paper(0)
    x_ref = torch.tensor([40.0, 10.0, 0, 0, 0, 0], dtype=DT)

    class Shifted(torch.nn.Module):  # a positive, smooth cost around the target
        def __init__(self):
            super().__init__()
            self.net = net

        def forward(self, x):
            e = (x - x_ref) / 40.0
            return 10.0 * (e[..., :2] ** 2).sum(-1, keepdim=True) + 0.1 * self.net(e) ** 2

    theta = ts.MPCParameters(3, 2, x_ref, theta_h=0.3, terminal_cost=ts.NeuralTerminalCost(Shifted()),
                             learn=("terminal",))
    mpc = ts.ScenarioTreeMPC.paper(mission, horizon=6, theta=theta, sqp=SQPSettings(kkt_tol=1e-10, max_iter=200),
                                   qp_tol=1e-12)
    sol = mpc.value(START, warm_start=None)
    assert sol.status == "converged"
    w = net[2].weight
    g = torch.autograd.grad(sol.value, w)[0]
    for idx in (0, 3, 7):
        fd = central_difference(_converged_value(lambda: mpc.value(START)), w, idx, 1e-4)
        assert abs(float(g.view(-1)[idx]) - fd) <= 1e-6 * max(1.0, abs(fd))


def test_batched_states(mpc):
    states = torch.stack((START, NEAR_OBSTACLE))
    sol = mpc.value(states, warm_start=None)
    assert sol.value.shape == (2,) and sol.action.shape == (2, 3) and sol.states.shape[0] == 2
    single = mpc.value(NEAR_OBSTACLE, warm_start=None)
    assert abs(float(sol.value[1].detach()) - float(single.value.detach())) <= 1e-8 * abs(float(single.value.detach()))
    assert sol.solver == ["sqp", "sqp"] and len(sol) == 2
    # each element warm-starts from its own entry of a batched solution: at the same states a
    # converged primal-dual point needs no QP, and element 1 is element 1
    again = mpc.value(states, warm_start=sol)
    assert again.iterations == [0, 0] and torch.equal(again.states, sol.states)
    assert torch.equal(sol[1].states, sol.states[1]) and sol[1].status == sol.status[1]
    with pytest.raises(ValueError, match="batch of 2"):
        mpc.value(states[:1], warm_start=sol)
    with pytest.raises(IndexError):
        sol[2]


def test_failure_is_a_status_and_a_warning_never_a_gradient():
    mpc = make_mpc(horizon=8, fallback=None)
    mpc.settings = SQPSettings(max_iter=1, kkt_tol=1e-12)
    with pytest.warns(MPCSolveWarning, match="status"):
        sol = mpc.value(START, warm_start=None)
    assert sol.status == "max_iter" and not sol.ok
    assert not sol.value.requires_grad
    mpc.raise_on_failure = True
    with pytest.raises(MPCSolveError, match="max_iter"):
        mpc.value(START, warm_start=None)


def test_bad_input(mpc):
    with pytest.raises(ValueError, match="state"):
        mpc.value(torch.zeros(5, dtype=DT))
    with pytest.raises(ValueError, match="empty batch"):
        mpc.value(torch.empty(0, 6, dtype=DT))
    with pytest.raises(ValueError, match="empty batch"):
        mpc.q_value(torch.empty(0, 6, dtype=DT), torch.empty(0, 3, dtype=DT))
    with pytest.raises(ValueError, match="state"):
        mpc.value(torch.tensor([0, 0, float("nan"), 0, 0, 0], dtype=DT))
    with pytest.raises(ValueError, match="action"):
        mpc.q_value(START, torch.tensor([0.0, 9.0, 1.0], dtype=DT))
    with pytest.raises(ValueError, match="action"):
        mpc.q_value(START, torch.zeros(2, dtype=DT))
    with pytest.raises(ValueError, match="input_weights"):
        ts.MPCParameters(3, 2, torch.zeros(6), input_weights=(-1.0, 1.0, 1.0))
    with torch.no_grad():
        mpc.theta.theta_h[0, 0] = -0.5
    try:
        with pytest.raises(ValueError, match="theta_h"):
            mpc.value(START)
    finally:
        with torch.no_grad():
            mpc.theta.theta_h[0, 0] = 0.3
    with pytest.raises(ValueError, match="learnable"):
        mpc.theta.set_learnable(["nonsense"])


@pytest.mark.parametrize("state, rel_step", [(START, 1e-2), (NEAR_OBSTACLE, 1e-2), (FAST, 1e-3)],
                         ids=["start", "obstacle active", "obstacle and bounds"])
def test_solution_sensitivities_match_finite_differences(any_mpc, state, rel_step):
    """d pi/d theta and d x*/d theta by implicit differentiation of the KKT conditions."""
    mpc = any_mpc
    probe = torch.tensor([1.0, -2.0, 3.0], dtype=DT)

    def loss(sol):  # the first input (the policy) and a predicted failure-scenario state
        return (sol.action * probe).sum() + sol.states[1, -1, 0] - 0.5 * sol.states[2, 4, 1]

    sol = mpc.value(state, warm_start=None)
    assert sol.status == "converged" and sol.action.requires_grad
    # a perturbation of 1e-3 of a 1e-4 weight moves the KKT residual less than the tolerance:
    # polish every perturbed solve with two SQP steps from the nominal optimum
    nominal = mpc.settings
    try:
        mpc.settings = dataclasses.replace(nominal, min_iter=2)
        params = _flat_params(mpc)
        grads = torch.autograd.grad(loss(sol), params, allow_unused=True)
        checked = 0
        for p, g in zip(params, grads):
            g = torch.zeros_like(p) if g is None else g
            for idx in range(0, p.numel(), 1 if p.numel() <= 6 else 5):
                base = p.detach().reshape(-1)[idx].item()
                if base <= 0:  # zero weights sit on the boundary of theta's feasible set
                    continue
                # relative (weights span 1e-4 .. 1e3).  The step is a trade: the perturbed solves'
                # KKT floor (~3e-11) puts ~2e-6 of noise into a 0.1 % difference (measured at the
                # obstacle state, theta_h: 1.79085650 / 1.79085610 / 1.79085773 at 0.1 / 0.03 /
                # 0.01 % against 1.79085841 analytic; 1.79085835 at 1 %), while at FAST an input
                # bound changes its activity within 1 % (a kink): 1 % elsewhere, 0.1 % at FAST
                h = rel_step * base
                d_loss = central_difference(_converged_value(lambda: mpc.value(state), of=loss), p, idx, h)
                # compare d loss / d log(theta_i) = theta_i d loss / d theta_i: the unit in which
                # a 1e-4 weight and a 1e3 slack weight are alike (and FD noise is 1e-11 / 1e-3)
                fd = base * d_loss
                an = base * float(g.reshape(-1)[idx])
                assert abs(an - fd) <= 1e-6 * max(abs(fd), 1.0), (p.shape, idx, an, fd)
                checked += 1
    finally:
        mpc.settings = nominal
    assert checked >= 12


def test_disturbance_enters_every_branch_model_additively(mpc):
    d = torch.tensor([0.03, -0.02, 0.001, 0.01, -0.02, 0.003], dtype=DT)
    sol = mpc.value(NEAR_OBSTACLE, warm_start=None, disturbance=d)
    assert sol.status == "converged"
    for k, branch in enumerate(mpc.tree.branches):
        nxt = mpc.vessel.step(sol.states[k, :-1], sol.inputs[k], mpc.dt, failed=branch.failed) + d
        assert (nxt - sol.states[k, 1:]).abs().max() < 1e-8
    # a different model, so a different plan; d = 0 is the paper's problem exactly
    plain = mpc.value(NEAR_OBSTACLE, warm_start=None)
    zero = mpc.value(NEAR_OBSTACLE, warm_start=None, disturbance=torch.zeros(6, dtype=DT))
    assert (sol.states - plain.states).abs().max() > 1e-3
    assert torch.allclose(zero.states, plain.states, rtol=0, atol=1e-8)  # (PIQP update history: last bits)
    # the value gradient is the envelope one at the disturbed model's solution (d carries no theta)
    sol.value.backward()
    assert all(p.grad is None or torch.isfinite(p.grad).all() for p in mpc.parameters())
    mpc.zero_grad()


def test_disturbance_bad_input(mpc):
    # one state takes one shape of disturbance; a batch of 2 also takes [2, 6]
    with pytest.raises(ValueError, match=r"disturbance must have shape \[6\], got \[5\]$"):
        mpc.value(START, disturbance=torch.zeros(5, dtype=DT))
    with pytest.raises(ValueError, match=r"disturbance must have shape \[6\] or \[2, 6\], got \[3, 6\]$"):
        mpc.value(torch.stack([START, START]), disturbance=torch.zeros(3, 6, dtype=DT))
    with pytest.raises(ValueError, match="disturbance contains NaN"):
        mpc.value(START, disturbance=torch.full((6,), float("nan"), dtype=DT))


def test_observer_converges_geometrically_to_a_constant_model_error():
    vessel = ts.CyberShip2()
    d = torch.tensor([0.02, -0.05, 0.004, 0.01, 0.03, -0.002], dtype=DT)
    obs = ts.mpc.PredictionErrorObserver(vessel, 0.5, gain=0.4)
    s = START.clone()
    a = torch.tensor([0.5, 3.0, 2.0], dtype=DT)
    for n in range(1, 16):
        s1 = vessel.step(s, a, 0.5) + d  # a plant whose one-step map is the model's plus d
        est = obs.update(s, a, s1)
        # d_hat_n = (1 - (1 - beta)^n) d exactly (up to rounding), whatever the states
        assert torch.allclose(est, (1 - 0.6**n) * d, rtol=0, atol=1e-12)
        s = s1
    state = obs.state_dict()
    obs.reset()
    assert torch.equal(obs.estimate, torch.zeros(6, dtype=DT))
    obs.load_state_dict(state)
    assert torch.allclose(obs.estimate, (1 - 0.6**15) * d, atol=1e-12)
    with pytest.raises(ValueError, match="gain must be in"):
        ts.mpc.PredictionErrorObserver(vessel, 0.5, gain=0.0)


# 0.5 m east of obstacle 1's centre line, heading north at it, warm-started from a plan made
# 3.5 m further west: the warm and the cold solve converge to different local optima (the cold
# one lower: 3980.07 against 4132.37), so the restart must take the cold one
HEAD_ON = torch.tensor([8.0, 5.0, 0.0, 0.8, 0.0, 0.0], dtype=DT)
HEAD_ON_FROM = torch.tensor([8.0, 1.5, 0.0, 0.8, 0.0, 0.0], dtype=DT)


@pytest.mark.parametrize("s, source, differ", [(NEAR_OBSTACLE, START, False), (HEAD_ON, HEAD_ON_FROM, True)],
                         ids=["same optimum", "two optima"])
def test_a_stalled_warm_solve_is_restarted_cold_and_the_lower_optimum_kept(s, source, differ):
    """``restart_progress``: a converged warm V solve whose plan gets less than that much closer
    to the target is solved cold too, and the solution with the lower cost is returned -- the
    two solves made separately, up to the QP solvers' history."""
    plain = make_mpc()
    first = plain.value(source, warm_start=None)
    d0 = float((s[:2] - plain.x_ref[:2]).norm())
    warm = plain.value(s, warm_start=first)
    cold = plain.value(s, warm_start=None)
    assert warm.status == cold.status == "converged"
    gap = float(warm.value.detach()) - float(cold.value.detach())
    assert (abs(gap) > 1e-6) == differ  # measured: 0 and 152
    progress = d0 - float((warm.states[0, -1, :2] - plain.x_ref[:2]).detach().norm())
    # a threshold above the warm plan's progress (and below d0 / 2): the restart must run
    rp = min(progress + 1.0, 0.49 * d0)
    assert progress < rp
    restarting = make_mpc(restart_progress=rp)
    sol = restarting.value(s, warm_start=first)
    assert sol.stats.restart and sol.stats.restart_iterations >= 1
    # the warm start of the next solve is the solution returned
    assert np.array_equal(restarting._warm.X, sol.states.detach().numpy().reshape(-1, 6))
    best = cold if gap > 0 else warm
    # the same solves, up to the QP solver objects' history (reused ones differ in the last bits)
    assert torch.allclose(sol.value, best.value, rtol=1e-11, atol=1e-8)
    assert torch.allclose(sol.states, best.states, rtol=0, atol=1e-6)
    if differ:
        assert sol.stats.restart_taken
        return
    # a Q solve (first input fixed) and a cold V solve are never restarted
    assert not restarting.q_value(s, sol.action.detach(), warm_start=sol).stats.restart
    assert not restarting.value(s, warm_start=None).stats.restart
    # a plan that gets closer by more than the threshold is kept as it is
    assert progress > 0.01 and not make_mpc(restart_progress=0.01).value(s, warm_start=first).stats.restart
    for bad in (0.0, -1.0, float("nan"), "1", True):
        with pytest.raises(ValueError, match="restart_progress"):
            make_mpc(restart_progress=bad)


def test_current_observer_recovers_a_uniform_current_and_predicts_through_turns():
    """In a uniform current the plant in T_c coordinates is the model plus the drift v_c dt
    (Galilean invariance): the estimate converges to the current (what remains is RK4's
    coordinate dependence at dt = 0.5 s against the plant's 10 substeps), and through a turn
    its one-step predictions beat the additive d_hat's, which holds a body-frame velocity
    error that the turn rotates away."""
    vessel = ts.CyberShip2()
    current = torch.tensor([-0.25, 0.1], dtype=DT)
    obs = ts.mpc.CurrentObserver(vessel, 0.5, gain=0.3)
    add = ts.mpc.PredictionErrorObserver(vessel, 0.5, gain=0.3)
    s = START.clone()
    errors = {"current": [], "additive": []}
    for k in range(60):
        a = torch.tensor([2.0 if (k // 15) % 2 else -2.0, 6.0, 4.0], dtype=DT)  # alternating bow thrust
        s1 = vessel.step(s, a, 0.5, current=current, substeps=10)
        # one-step prediction of the next position by each observer's model, before updating
        pred_c = vessel.step(obs.model_state(s), a, 0.5) + obs.disturbance
        pred_a = vessel.step(add.model_state(s), a, 0.5) + add.disturbance
        if k >= 30:
            errors["current"].append(float((pred_c[:2] - s1[:2]).norm()))
            errors["additive"].append(float((pred_a[:2] - s1[:2]).norm()))
        obs.update(s, a, s1)
        add.update(s, a, s1)
        s = s1
    assert float((obs.estimate - current).norm()) < 1e-3  # measured 3e-6
    assert float(abs(s[2] - START[2])) > 2 * math.pi  # the ship really turned (the unstable yaw)
    # measured: median position errors 2.6e-5 m against 1.1e-2 m
    assert np.median(errors["current"]) < 0.01 * np.median(errors["additive"])
    # T_c subtracts J(psi)^T v_c from the body velocities only
    shifted = obs.model_state(s)
    c, sn = torch.cos(s[2]), torch.sin(s[2])
    v_c = obs.estimate
    assert torch.equal(shifted[:3], s[:3]) and torch.equal(shifted[5], s[5])
    assert torch.allclose(shifted[3:5], s[3:5] - torch.stack((c * v_c[0] + sn * v_c[1], -sn * v_c[0] + c * v_c[1])),
                          atol=1e-15)
    state = obs.state_dict()
    obs.reset()
    assert torch.equal(obs.estimate, torch.zeros(2, dtype=DT))
    obs.load_state_dict(state)
    assert torch.equal(obs.estimate, torch.tensor(state["estimate"], dtype=DT))
    with pytest.raises(ValueError, match="gain must be in"):
        ts.mpc.CurrentObserver(vessel, 0.5, gain=1.5)
    with pytest.raises(ValueError, match="NaN or inf"):
        obs.update(s, torch.full((3,), float("nan"), dtype=DT), s)


def test_sqp_recovers_where_the_trust_region_alone_stalled():
    """A closed-loop state of a training run (the trainer's MPC, cold start) where, after one
    accepted step, every QP step was ~75 m long whatever rho: with x_0 fixed the linearised
    dynamics of the unstable ship admit no short step that closes the defects.  Retries that
    close only part of the defects converge; before, the solve ended 'no_progress'.

    The MPC is the trainer's as it was when the state was recorded: failure scenarios' thrust
    weights 1e-3.  (With today's 1e-2 this cold start ends 'qp_failed' after the relaxed step:
    a known hard state, see the README's notes on failed solves.)"""
    from trainers.build import build_mpc
    from trainers.config import default_config

    cfg = default_config()
    cfg.theta.input_weights = [[1e-2] * 3, [1e-3] * 3, [1e-3] * 3]
    mpc = build_mpc(cfg, ts.Mission.paper(0))
    s = torch.tensor([4.183624652703051, 0.9108537051197677, 0.4090187061574341,
                      1.0529320280841676, -0.18513963134377914, 0.23221856123115425], dtype=DT)
    sol = mpc.value(s, warm_start=None)
    assert sol.status == "converged", (sol.status, sol.kkt_residual)


def test_compiled_sqp_pieces_equal_the_definitions(any_mpc):
    """The SQP's compiled cost, obstacles and terminal model (for speed) agree with the NLP's
    definition evaluated in torch and with the environment's ellipses, to rounding, at an
    arbitrary point."""
    from torchship.mpc.sqp import SQPProblem

    mpc = any_mpc
    sol = mpc.value(NEAR_OBSTACLE, warm_start=None)
    theta = {k: v.detach() for k, v in mpc.theta.named_parameters() if "." not in k}
    pb = SQPProblem(mpc.nlp, mpc._subproblem(False), theta, mpc.theta.terminal_cost)
    g = torch.Generator().manual_seed(0)
    X = sol.states.detach().reshape(-1, 6) + 0.3 * torch.randn(sol.states.numel() // 6, 6, generator=g, dtype=DT)
    U = torch.rand(mpc.tree.num_nodes, 3, generator=g, dtype=DT) * 3.0
    S = torch.rand(X.shape[0], len(mpc.obstacles), generator=g, dtype=DT)
    with torch.no_grad():
        ref = float(mpc.cost(X, U, S))
    assert pb.cost(X.numpy(), U.numpy(), S.numpy()) == pytest.approx(ref, rel=1e-13)
    h, dh = pb.obstacles(X[:, :2].numpy())
    for j, ob in enumerate(mpc.obstacles):  # the environment's own ellipses
        P = X[:, :2].clone().requires_grad_()
        h_ref = ob.h(P)
        (dh_ref,) = torch.autograd.grad(h_ref.sum(), P)
        h_ref = h_ref.detach()
        assert abs(h[:, j] - h_ref.numpy()).max() < 1e-13 and abs(dh[:, j] - dh_ref.numpy()).max() < 1e-13
    XN = X[pb.sub.rows.terminal]
    # against autograd's gradient and Hessian of the module's forward (rows are separable:
    # the Hessian of the sum is block diagonal, one 6x6 block per scenario)
    vf = mpc.theta.terminal_cost
    with torch.no_grad():
        value = vf(XN)
    total = lambda x: vf(x).sum()  # noqa: E731
    grad = torch.func.grad(total)(XN)
    hess = torch.autograd.functional.hessian(total, XN)
    blocks = torch.stack([hess[k, :, k, :] for k in range(XN.shape[0])])
    generic = ts.TerminalCost.quadratic_model(vf, XN)  # the path a neural V^f takes
    for mine, theirs, other in zip(pb.terminal(XN.numpy()), (value, grad, blocks), generic):
        assert abs(mine - theirs.detach().numpy()).max() < 1e-13
        assert abs(mine - other.numpy()).max() < 1e-13
    if pb._vf_weights is None:  # the distance term: a full (x, y) Hessian block, still PSD
        H = pb.terminal(XN.numpy())[2]
        assert abs(H[:, 0, 1]).max() > 1e-6 and torch.linalg.eigvalsh(torch.from_numpy(H)).min() > -1e-12


def test_heading_cost_is_periodic_in_psi():
    """With a heading weight, V and Q at psi and psi + 2 pi k agree (the ship's psi counts
    turns; the problem is 2 pi-periodic) and the predictions keep the caller's psi; a warm
    start across a 2 pi jump of the frame still starts from the previous solution."""
    mpc = make_mpc(horizon=6)
    with torch.no_grad():
        mpc.theta.state_weights[:, 2] = 0.05
    turn = torch.tensor([0.0, 0.0, 2 * torch.pi, 0.0, 0.0, 0.0], dtype=DT)
    base = mpc.value(NEAR_OBSTACLE, warm_start=None)
    a = base.action.detach() * 0.9
    q_base = mpc.q_value(NEAR_OBSTACLE, a, warm_start=None)
    for k in (1, -2):
        sol = mpc.value(NEAR_OBSTACLE + k * turn, warm_start=None)
        assert sol.status == "converged"
        assert sol.value.item() == pytest.approx(base.value.item(), rel=1e-9)
        assert torch.allclose(sol.states - k * turn, base.states, atol=1e-8, rtol=0)
        assert torch.equal(sol.states[:, 0], (NEAR_OBSTACLE + k * turn).expand(3, 6))
        q = mpc.q_value(NEAR_OBSTACLE + k * turn, a, warm_start=None)
        assert q.value.item() == pytest.approx(q_base.value.item(), rel=1e-9)
    # the frame jumps by 2 pi between two solves: the shifted warm start is turned with it, so
    # the next step's solve is the same with and without the jump
    nxt = base.states[0, 1].detach()
    mpc.value(NEAR_OBSTACLE, warm_start=None)
    plain = mpc.value(nxt)
    mpc.value(NEAR_OBSTACLE, warm_start=None)
    jumped = mpc.value(nxt + turn)
    assert plain.status == jumped.status == "converged"
    assert jumped.iterations == plain.iterations
    assert jumped.value.item() == pytest.approx(plain.value.item(), rel=1e-9)


def test_under_no_grad_a_solve_is_the_same_without_autograd():
    """torch.no_grad(): the same solution bit for bit, no graph to theta (value, states); the
    value is the same Lagrangian summed in numpy (equal to rounding)."""
    mpc = make_mpc(horizon=8)
    ref = mpc.value(NEAR_OBSTACLE, warm_start=None)
    with torch.no_grad():
        sol = mpc.value(NEAR_OBSTACLE, warm_start=None)
    assert ref.value.requires_grad and ref.states.requires_grad
    assert not sol.value.requires_grad and not sol.states.requires_grad
    assert torch.equal(sol.states, ref.states.detach()) and torch.equal(sol.action, ref.action.detach())
    assert sol.value.dtype == torch.float64 and sol.value.shape == ref.value.shape
    assert abs(sol.value.item() - ref.value.item()) <= 1e-12 * abs(ref.value.item())


def _kkt_components_reference(problem, X, U, S, d, lin):
    """SQPProblem.kkt_components written with numpy (the compiled kernel's reference)."""
    sub = problem.sub
    At_lam = lambda M, v: np.einsum("nab,na->nb", M, v)  # noqa: E731  each row's M^T v
    lam, mu, zeta = d.lam_dyn, d.mu_obs, d.zeta
    gX = 2.0 * problem.Wx * (X - problem.x_ref)
    gX[sub.rows.terminal] += problem.gamma_N * lin.dVf
    gX[sub.rows.next] += lam
    gX[sub.rows.prev] -= At_lam(lin.A, lam)
    gX[:, :2] += (mu[..., None] * lin.dh).sum(1)
    gX[sub.rows.first] = 0.0
    gU = 2.0 * problem.Wu_node * U - problem.node_sum @ At_lam(lin.B, lam)
    gU += d.z_hi - d.z_lo
    if d.lam_a is not None:
        gU[0] += d.lam_a
    lo, hi = problem.a_min, problem.a_max
    viol = lin.h + problem.theta_h_row - S
    free = slice(1, None) if d.lam_a is not None else slice(None)
    pos = lambda *arrays: max(float(np.maximum(a, 0.0).max(initial=0.0)) for a in arrays)  # noqa: E731
    absmax = lambda *arrays: max(float(np.abs(a).max(initial=0.0)) for a in arrays)  # noqa: E731
    w = np.maximum(problem.omega_row, 1e-12)
    duals = [d.lam_dyn, d.mu_obs, d.zeta, d.z_lo, d.z_hi] + ([d.lam_a] if d.lam_a is not None else [])
    return {
        "stationarity": max(absmax(gX, gU, problem.omega_row - mu - zeta), pos(-mu, -zeta)),
        "primal": max(absmax(X[sub.rows.next] - lin.F), pos(viol, -S, lo - U, U - hi)),
        "complementarity": absmax(mu / w * viol, zeta / w * S, (d.z_lo * (U - lo))[free], (d.z_hi * (hi - U))[free]),
        "mean": sum(float(np.abs(v).sum()) for v in duals) / sum(v.size for v in duals),
    }


def test_the_compiled_kkt_residual_equals_its_numpy_reference(monkeypatch):
    """Every KKT evaluation of a V and a Q solve near an obstacle (and the same point with
    multipliers of the wrong sign and perturbed bounds' multipliers): the kernel's parts equal
    the numpy reference's to rounding."""
    from torchship.mpc import sqp

    compiled = sqp.SQPProblem.kkt_components
    seen = []

    def both(self, X, U, S, d, lin):
        out = compiled(self, X, U, S, d, lin)
        rng = np.random.default_rng(len(seen))
        wrong = dataclasses.replace(d, mu_obs=d.mu_obs - rng.uniform(0, 1, d.mu_obs.shape),
                                    z_lo=d.z_lo + rng.uniform(0, 1, d.z_lo.shape))
        for duals in (d, wrong):
            got, ref = compiled(self, X, U, S, duals, lin), _kkt_components_reference(self, X, U, S, duals, lin)
            for key in ("stationarity", "primal", "complementarity"):
                assert got[key] == pytest.approx(ref[key], rel=1e-12, abs=1e-300), key
            assert got["scale"] == pytest.approx(max(100.0, ref["mean"]) / 100.0, rel=1e-12)
        seen.append(d.lam_a is not None)
        return out

    monkeypatch.setattr(sqp.SQPProblem, "kkt_components", both)
    mpc = make_mpc(horizon=8)
    v = mpc.value(NEAR_OBSTACLE, warm_start=None)
    mpc.q_value(NEAR_OBSTACLE, v.action.detach() * 0.5, warm_start=None)
    assert any(seen) and not all(seen)  # both problems were checked


def _qp_values_reference(problem, X, U, lin, x0, a, prox, hess=None, pos_diag=None, relax=0.0):
    """SQPProblem.qp_values written with numpy (the compiled kernels' reference)."""
    from torchship.mpc.sqp import _rowwise

    sub = problem.sub
    Xp, Up = X[sub.rows.prev], U[problem.rows.node_of_step]
    c = lin.F - _rowwise(lin.A, Xp) - _rowwise(lin.B, Up)
    if relax:
        c = c + relax * (X[sub.rows.next] - lin.F)
    rho_x = np.full_like(X, prox)
    rho_x[sub.rows.first] = 0.0
    qx = -2.0 * problem.Wx * problem.x_ref - 2.0 * rho_x * X
    qx[sub.rows.terminal] += problem.gamma_N * (lin.dVf - _rowwise(lin.Hpsd, X[sub.rows.terminal]))
    qu = -2.0 * prox * U
    if pos_diag is not None:
        qx[:, :2] -= pos_diag * X[:, :2]
    if hess is not None:
        Hz = _rowwise(hess, np.concatenate((Xp, Up), axis=1))
        qx[sub.rows.prev] -= Hz[:, :6]
        qu = qu - problem.node_sum @ Hz[:, 6:]
    out = {"c": c, "W": problem.Wx + rho_x, "qx": qx, "Wu": problem.Wu_node + prox, "qu": qu}
    if sub.No:
        out["g"] = lin.h - (lin.dh * X[:, None, :2]).sum(-1) + problem.theta_h_row
        out["G"] = lin.dh.transpose(1, 0, 2).reshape(-1, 2)
    return out


def test_the_compiled_qp_data_equals_its_numpy_reference(monkeypatch):
    """Every QP of a V and a Q solve near an obstacle (exact, convexified and relaxed ones; the
    same data also without curvature): the kernels' arrays equal the numpy reference's."""
    from torchship.mpc import sqp

    compiled = sqp.SQPProblem.qp_values
    seen = set()

    def both(self, X, U, lin, x0, a, prox, hess=None, pos_diag=None, relax=0.0):
        out = compiled(self, X, U, lin, x0, a, prox, hess, pos_diag, relax)
        for args in ((hess, pos_diag, relax), (None, None, 0.5)):
            got = compiled(self, X, U, lin, x0, a, prox, *args)
            ref = _qp_values_reference(self, X, U, lin, x0, a, prox, *args)
            for key, want in ref.items():
                np.testing.assert_allclose(got[key], want, rtol=1e-13, atol=1e-12, err_msg=key)
        seen.add((hess is not None, a is not None))
        return out

    monkeypatch.setattr(sqp.SQPProblem, "qp_values", both)
    mpc = make_mpc(horizon=8)
    v = mpc.value(NEAR_OBSTACLE, warm_start=None)
    mpc.q_value(NEAR_OBSTACLE, v.action.detach() * 0.5, warm_start=None)
    assert {(True, False), (True, True)} <= seen


def test_the_terminal_costs_closed_form_model_and_factor():
    """QuadraticTerminalCost's compiled closed form against torch autograd (value, gradient,
    Hessian) with a distance term, and its factor: Lt^T Lt = scale H (PSD), also where a
    weight is 0 and where the state is at the reference."""
    from torchship.mpc.parameters import QuadraticTerminalCost, quadratic_terminal_factor, quadratic_terminal_np

    rng = np.random.default_rng(3)
    w = rng.uniform(0.0, 2.0, (3, 6))
    w[1, 0] = 0.0  # a zero weight on x: the (x, y) block's pivot can vanish
    vf = QuadraticTerminalCost(torch.tensor(w), torch.zeros(6, dtype=DT), distance_weights=[5.0, 0.0, 20.0],
                               smoothing=0.5)
    for x in (rng.normal(0, 3, (3, 6)), np.zeros((3, 6))):
        V, g, H = vf.model_np(x)
        xt = torch.tensor(x, requires_grad=True)
        Vt = vf(xt)
        gt = torch.autograd.grad(Vt.sum(), xt)[0]
        Ht = torch.stack([torch.autograd.functional.hessian(lambda z, k=k: vf(z.expand(3, 6))[k], xt[k].detach())
                          for k in range(3)])
        np.testing.assert_allclose(V, Vt.detach().numpy(), rtol=1e-13)
        np.testing.assert_allclose(quadratic_terminal_np(x, *vf.numpy_arrays()), V, rtol=1e-15)  # the merit's
        np.testing.assert_allclose(g, gt.numpy(), rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(H, Ht.numpy(), rtol=1e-12, atol=1e-14)
        Lt = quadratic_terminal_factor(H, 0.7)
        np.testing.assert_allclose(np.einsum("kai,kaj->kij", Lt, Lt), 0.7 * H, rtol=1e-12, atol=1e-14)


def test_the_experiments_start_state_converges_by_sqp_with_the_merits_obstacle_term(monkeypatch):
    """The experiment's MPC at the missions' start state: the SQP converges on its own within
    its 50 iterations. Without the obstacle term mu^T min(h + theta^h, 0) in the merit the
    step ratio stays at ~0.64 along an active ellipse, rho never shrinks and the same solve
    crawls (measured: 47 iterations, or max_iter with a fixed push of the QP's warm start)."""
    from torchship.mpc import sqp
    from trainers.build import build_missions, build_mpc
    from trainers.config import validate_config

    cfg = validate_config()
    mission = build_missions(cfg)[1][1]
    start = torch.as_tensor(mission.start)
    mpc = build_mpc(cfg, mission)
    mpc.fallback = None
    with torch.no_grad():
        sol = mpc.value(start, warm_start=None)
    assert sol.status == "converged" and sol.solver == "sqp" and sol.iterations <= 30, (sol.status, sol.iterations)
    merit = sqp.SQPProblem.merit
    monkeypatch.setattr(sqp.SQPProblem, "merit", lambda self, X, U, lam, pen, lin, mu=None: merit(self, X, U, lam, pen, lin))
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", MPCSolveWarning)
        without = mpc.value(start, warm_start=None)
    assert without.status != "converged" or without.iterations > 40, (without.status, without.iterations)


def test_an_mpc_without_obstacles_solves_cold_warm_and_q():
    """No obstacles: the compiled SQP kernels get [nx, 0] obstacle arrays; V cold and warm and
    Q converge."""
    mpc = make_mpc(horizon=8)
    free = ts.ScenarioTreeMPC(mpc.vessel, mpc.tree, [], mpc.x_ref, dt=mpc.dt)
    v = free.value(START, warm_start=None)
    warm = free.value(START + 0.01)
    q = free.q_value(START, v.action.detach())
    assert v.status == warm.status == q.status == "converged"
    assert v.slacks.shape[-1] == 0 and torch.isfinite(v.value)


def test_the_value_carries_the_dynamics_term_of_the_defects_left(monkeypatch):
    """V is the Lagrangian at the returned point, lam^T c of the dynamics defects included: at
    the default kkt_tol 1e-6 it equals the tightly converged value (kkt_tol 1e-10) to 1e-9
    relative, where Phi + mu^T (h + theta^h - sigma) alone is 4e-8 off (a state near the
    target with V ~ 3, from the hard-state suite)."""
    from torchship.mpc import sqp

    s = torch.tensor([35.66351196001362, 13.255111545554435, 0.6700123395200417,
                      0.9483455292791979, 0.017449996586169136, 0.2610434542726609], dtype=DT)
    terms = []
    real = sqp.SQPProblem.dynamics_term
    monkeypatch.setattr(sqp.SQPProblem, "dynamics_term", lambda self, *a: terms.append(real(self, *a)) or terms[-1])
    mission = ts.Mission.paper(0)
    values = []
    for tol in (1e-6, 1e-10):
        mpc = ts.ScenarioTreeMPC.paper(mission, sqp=SQPSettings(kkt_tol=tol, max_iter=200, stall_iter=None),
                                       fallback=None)
        sol = mpc.value(s, warm_start=None)
        assert sol.status == "converged"
        values.append(sol.value.item())
    loose, tight = values
    assert abs(loose - tight) <= 1e-9 * abs(tight), (loose, tight)
    assert abs(loose - terms[0] - tight) > 1e-8 * abs(tight), (terms[0], loose, tight)
