"""ScenarioTreeNLP: the data every solver of the NLP is built from, against the objects it
was built from."""

import numpy as np
import pytest
import torch

import torchship as ts


def test_nlp_data_matches_the_model_and_the_obstacles():
    mission = ts.Mission.paper(0)
    mpc = ts.ScenarioTreeMPC.paper(mission)
    nlp = mpc.nlp
    P = np.random.default_rng(0).uniform(-5.0, 45.0, (50, 2))
    h, dh = nlp.obstacles(P)
    for j, ob in enumerate(mission.obstacles):
        Pt = torch.as_tensor(P).clone().requires_grad_()
        h_ref = ob.h(Pt)
        (g_ref,) = torch.autograd.grad(h_ref.sum(), Pt)
        h_ref = h_ref.detach()
        assert np.allclose(h[:, j], h_ref.numpy(), rtol=0, atol=1e-13)
        assert np.allclose(dh[:, j], g_ref.numpy(), rtol=0, atol=1e-13)
    x = np.random.default_rng(1).normal(size=(7, 6))
    a = np.random.default_rng(2).uniform(0.0, 2.0, (7, 3))
    ref = mpc.vessel.step(torch.as_tensor(x), torch.as_tensor(a), mpc.dt).numpy()
    assert np.allclose(nlp.step(x, a), ref, rtol=0, atol=1e-12)
    # the paper's tree: f2 dead in scenario 1 and f3 in scenario 2 after the shared first input
    dead = nlp.dead_inputs()
    node = mpc.tree.node_index
    assert not dead[node[0, 0]].any()
    assert dead[node[1, 5]].tolist() == [False, True, False] and dead[node[2, 5]].tolist() == [False, False, True]
    assert nlp.masks.shape == (3, mpc.tree.horizon, 3)


def _random_point(mpc, seed):
    """States, input nodes, slacks, obstacle multipliers and theta at random (not a solution)."""
    rng = np.random.default_rng(seed)
    M, N, No = mpc.tree.num_scenarios, mpc.tree.horizon, len(mpc.obstacles)
    X = rng.uniform(-5.0, 40.0, (M * (N + 1), 6))
    X[:, 2:] = rng.uniform(-0.5, 1.0, (X.shape[0], 4))  # heading and velocities a model step handles
    U = rng.uniform(-1.0, 2.0, (mpc.tree.num_nodes, 3))
    S, mu = rng.uniform(0.0, 1.0, (M * (N + 1), No)), rng.uniform(0.0, 5.0, (M * (N + 1), No))
    theta = {k: np.abs(rng.normal(size=v.shape)) for k, v in mpc.theta.nlp_parameters().items()}
    theta["gamma"] = np.array(0.93)
    vf = mpc.theta.terminal_cost
    with torch.no_grad():
        vf.distance_weights.copy_(torch.as_tensor(rng.uniform(0.1, 1.0, M)))
    return X, U, S, mu, theta


def test_one_definition_of_the_objective_in_numpy_torch_and_casadi():
    """Phi, h and the Lagrangian written once (ScenarioTreeNLP) give the same numbers on
    numpy arrays, torch tensors and CasADi SX, and the SQP's compiled pieces equal them."""
    import casadi as ca

    from torchship.mpc.parameters import quadratic_terminal
    from torchship.mpc.sqp import SQPProblem

    mpc = ts.ScenarioTreeMPC.paper(ts.Mission.paper(3))
    nlp, vf = mpc.nlp, mpc.theta.terminal_cost
    X, U, S, mu, theta = _random_point(mpc, 0)
    w, c, xr, eps = vf.numpy_arrays()

    def terminal_np(XN):
        return quadratic_terminal(XN, xr, w, c, eps)

    ref = nlp.lagrangian(X, U, S, mu, theta, terminal_np)
    t = {k: torch.tensor(v, requires_grad=True) for k, v in theta.items()}
    as_t = [torch.as_tensor(a) for a in (X, U, S, mu)]
    lag_t = nlp.lagrangian(*as_t, t, vf)
    assert float(lag_t.detach()) == pytest.approx(ref, rel=1e-14)
    # torch differentiates it in theta: dL/dtheta^h_kj = sum_i mu_kij, dL/domega_j = sum_{i<N} sigma_kij
    g_h, g_om, g_omf = torch.autograd.grad(lag_t, [t["theta_h"], t["omega"], t["omega_f"]])
    M, N1 = mpc.tree.num_scenarios, mpc.tree.horizon + 1
    assert np.allclose(g_h.numpy(), mu.reshape(M, N1, -1).sum(1), rtol=1e-14, atol=0)
    assert np.allclose(g_om.numpy(), S.reshape(M, N1, -1)[:, :-1].sum((0, 1)), rtol=1e-14, atol=0)
    assert np.allclose(g_omf.numpy(), S.reshape(M, N1, -1)[:, -1].sum(0), rtol=1e-14, atol=0)
    # CasADi: the same lines on symbols, evaluated at the point
    sx = [ca.SX.sym(n, *a.shape) for n, a in zip("XUSm", (X, U, S, mu))]
    th_sx = {k: ca.SX.sym(k, *(v.shape if v.ndim == 2 else (v.size, 1))) for k, v in theta.items()}
    Wsx, Csx = ca.SX.sym("w", *w.shape), ca.SX.sym("c", c.size)
    lag = nlp.lagrangian(*sx, th_sx, lambda XN: quadratic_terminal(XN, xr, Wsx, Csx, eps))
    f = ca.Function("L", [*sx, *th_sx.values(), Wsx, Csx], [lag])
    args = [X, U, S, mu, *(v.reshape(-1, 1) if v.ndim < 2 else v for v in theta.values()), w, c]
    assert float(f(*args)) == pytest.approx(ref, rel=1e-14)
    # the SQP's compiled cost, Lagrangian and obstacles (the numpy path of every iterate)
    pb = SQPProblem(nlp, mpc._subproblem(False), {k: torch.as_tensor(v) for k, v in theta.items()}, vf)
    assert pb.cost(X, U, S) == pytest.approx(nlp.objective(X, U, S, theta, terminal_np), rel=1e-13)
    assert pb.lagrangian(X, U, S, mu) == pytest.approx(ref, rel=1e-13)
    assert abs(pb.obstacles(X[:, :2])[0] - nlp.obstacle_h(X[:, :2])).max() < 1e-12
    assert abs(pb.terminal_value(X[pb.sub.rows.terminal]) - terminal_np(X[pb.sub.rows.terminal])).max() < 1e-12


def test_the_ipopt_nlp_is_built_from_the_same_definition():
    """IPOPT's objective and constraints at a random point of its layout: Phi of the NLP's
    definition, the RK4 defects and h + theta^h - sigma in the row layout's order."""
    import casadi as ca

    from torchship.mpc.ipopt import IpoptNLP, theta_vector

    mpc = ts.ScenarioTreeMPC.paper(ts.Mission.paper(3))
    nlp = mpc.nlp
    X, U, S, mu, theta = _random_point(mpc, 1)
    with torch.no_grad():
        for k, v in mpc.theta.nlp_parameters().items():
            v.copy_(torch.as_tensor(theta[k]))
    ip = IpoptNLP(nlp, mpc.theta.terminal_cost)
    M, N, No = mpc.tree.num_scenarios, mpc.tree.horizon, len(mpc.obstacles)
    s, d = X[0] + 0.1, np.full(6, 0.01)
    wv = ip._pack(X.reshape(M, N + 1, 6), U, S.reshape(M, N + 1, No))
    fg = ca.Function("fg", [ip._nlp["x"], ip._nlp["p"]], [ip._nlp["f"], ip._nlp["g"]])
    f, g = (np.asarray(v).ravel() for v in fg(wv, np.concatenate((s, theta_vector(mpc.theta), d))))
    with torch.no_grad():
        phi = float(mpc.cost(*(torch.as_tensor(a) for a in (X, U, S))))
    assert f[0] == pytest.approx(phi, rel=1e-13)
    sub = mpc._subproblem(False)
    masks = nlp.health[mpc.tree.branch_index.reshape(-1)]
    defects = X[sub.rows.next] - nlp.step(X[sub.rows.prev], U[sub.rows.node_of_step] * masks) - d
    gE = g[ip.gE]
    assert np.abs(gE[:, 0] - (X[sub.rows.first] - s)).max() < 1e-12
    assert np.abs(gE[:, 1:].reshape(-1, 6) - defects).max() < 1e-9
    tight = nlp.obstacle_h(X[:, :2]) + theta["theta_h"][nlp.rows.scen_of_row] - S
    assert np.abs(g[ip.gO].reshape(-1, No) - tight).max() < 1e-12
