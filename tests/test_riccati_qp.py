"""The Riccati interior-point backend against PIQP/Clarabel and the QP's KKT conditions.

The KKT conditions are checked in cvxpy's canonical data of the same subproblem (the matrices
PIQP receives), not with the backend's own residuals.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import scipy.sparse as sp
import torch

import torchship as ts
from torchship.mpc.backends.piqp import PIQPBackend
from torchship.mpc.backends.riccati import RiccatiBackend, RiccatiSettings, RiccatiSubproblem
from torchship.mpc.subproblem import QPResult, QPSubproblem
from torchship.mpc.tree import ScenarioTree

A_MIN, A_MAX = np.array([-2.0, 0.0, 0.0]), np.array([2.0, 8.0, 8.0])


def canonical_kkt(sub: QPSubproblem, values, hessian, pos_diag, res: QPResult) -> dict[str, float]:
    """Max-norm KKT residuals of ``res`` in the canonical data of ``sub``'s cvxpy problem.

    cvxpy's auxiliary variables (the terminal sum of squares) follow from their equalities and
    the multipliers the result does not carry (those rows and the dead-input rows) are the
    least-squares fit of stationarity: the residual is then the smallest one over them.
    """
    P_data, q, A, b, F, g = sub._problem_data(values)
    Pu = sub._assemble_P(P_data, hessian, pos_diag)
    P = (Pu + Pu.T - sp.diags(Pu.diagonal())).tocsr()
    n = sub.n_var
    x, known_col = np.zeros(n), np.zeros(n, bool)
    for cols, v in ((sub._xcol, res.X), (sub._ucol, res.U), (sub._scol, res.S)):
        x[cols] = v
        known_col[cols.ravel()] = True
    y, known_row = np.zeros(A.shape[0]), np.zeros(A.shape[0], bool)
    pairs = [(sub._dyn_rows, res.lam_dyn), (sub._x0_rows, res.lam_x0)]
    if sub._fix_rows is not None:
        pairs.append((sub._fix_rows, res.lam_a))
    for rows, v in pairs:
        y[rows] = v
        known_row[rows.ravel()] = True
    Ad = A.toarray()
    aux, other = ~known_col, ~known_row
    if aux.any():
        rhs = b[other] - Ad[other][:, known_col] @ x[known_col]
        x[aux] = np.linalg.lstsq(Ad[other][:, aux], rhs, rcond=None)[0]
    zu = np.zeros(F.shape[0])
    zu[sub._obs_rows] = res.mu_obs
    zl, zh = np.zeros(n), np.zeros(n)
    zl[sub._scol], zl[sub._ucol], zh[sub._ucol] = res.zeta, res.z_lo, res.z_hi
    grad = P @ x + q + F.T @ zu - zl + zh + Ad.T @ y
    fit = np.linalg.lstsq(Ad[other].T, -grad, rcond=None)[0]
    lbf, ubf = np.isfinite(sub._lb), np.isfinite(sub._ub)
    Fx = F @ x - g
    return {
        "stationarity": float(np.abs(grad + Ad[other].T @ fit).max()),
        "primal": float(max(np.abs(A @ x - b).max(), Fx.max(initial=0.0),
                            (sub._lb - x)[lbf].max(initial=0.0), (x - sub._ub)[ubf].max(initial=0.0))),
        "complementarity": float(max(np.abs(zu * Fx).max(initial=0.0), np.abs(zl[lbf] * (x - sub._lb)[lbf]).max(initial=0.0),
                                     np.abs(zh[ubf] * (sub._ub - x)[ubf]).max(initial=0.0))),
        "dual_sign": float(min(zu.min(initial=0.0), zl.min(initial=0.0), zh.min(initial=0.0))),
    }


def objective(sub: QPSubproblem, values, hessian, pos_diag, res: QPResult) -> float:
    X, U = res.X, res.U
    f = (values["W"] * X**2).sum() + (values["qx"] * X).sum() + (values["Wu"] * U**2).sum() + (values["qu"] * U).sum()
    Lt = values["Lt"].reshape(-1, 6, 6)
    f += sum(float(((Lt[k] @ X[sub.rows.terminal[k]]) ** 2).sum()) for k in range(sub.M))
    f += (values["omega"] * res.S).sum() if sub.No else 0.0
    if hessian is not None:
        z = np.concatenate((X[sub.rows.prev], U[sub.rows.node_of_step]), axis=1)
        f += 0.5 * np.einsum("na,nab,nb->", z, hessian, z)
    if pos_diag is not None:
        f += 0.5 * (pos_diag * X[:, :2] ** 2).sum()
    return float(f)


def random_qp(tree: ScenarioTree, No: int, seed: int, fix: bool) -> dict[str, np.ndarray]:
    """A convex QP of the subproblem's form with random, well-scaled data."""
    rng = np.random.default_rng(seed)
    M, N, nn = tree.num_scenarios, tree.horizon, tree.num_nodes
    nx, nd = M * (N + 1), M * N
    A = np.eye(6)[None] + 0.1 * rng.standard_normal((nd, 6, 6))
    B = 0.3 * rng.standard_normal((nd, 6, 3))
    values = {
        "A": A.reshape(nd, 36), "B": B.reshape(nd, 18), "c": 0.1 * rng.standard_normal((nd, 6)),
        "W": rng.uniform(0.1, 1.0, (nx, 6)), "qx": rng.standard_normal((nx, 6)),
        "Wu": rng.uniform(0.05, 0.5, (nn, 3)), "qu": rng.standard_normal((nn, 3)),
        "Lt": 0.5 * rng.standard_normal((M * 6, 6)), "x0": rng.standard_normal(6),
    }
    if No:
        G = rng.standard_normal((No, nx, 2))
        values["G"] = G.reshape(No * nx, 2)
        values["g"] = rng.uniform(-1.0, 0.5, (nx, No))  # some rows violated at p = 0
        values["omega"] = np.full((nx, No), 50.0)
    if fix:
        values["a"] = np.array([0.5, 1.0, 0.0])  # u_0 = a, one component on a bound value
    return values


def pair(tree, No, fix, dead=None, tol=1e-10, **kw):
    args = (tree, No, A_MIN, A_MAX)
    ref = QPSubproblem(*args, fix_first_input=fix, dead_inputs=dead, tol=tol)
    ric = RiccatiSubproblem(*args, fix_first_input=fix, dead_inputs=dead, tol=tol, settings=RiccatiSettings(rescue=False, **kw))
    return ref, ric


def assert_kkt(sub, values, H, pd, res, tol=1e-7):
    k = canonical_kkt(sub, values, H, pd, res)
    assert k["stationarity"] <= tol and k["primal"] <= tol and k["complementarity"] <= tol, k
    assert k["dual_sign"] >= -1e-12, k


# ---------------------------------------------------------------------------- convex QPs
@pytest.mark.parametrize("fix", [False, True])
def test_random_convex_qp_matches_piqp_and_clarabel(fix):
    tree = ScenarioTree(3, robust_horizon=1, horizon=3)
    dead = np.zeros((tree.num_nodes, 3), bool)
    dead[tree.node_index[1, 1:], 1] = True  # scenario 1's u_2 dead after the branching
    ref, ric = pair(tree, 2, fix, dead)
    cla = QPSubproblem(tree, 2, A_MIN, A_MAX, fix_first_input=fix, dead_inputs=dead, solver="clarabel", tol=1e-10)
    for seed in range(3):
        values = random_qp(tree, 2, seed, fix)
        a = ref.solve(values)
        c = cla.solve(values)
        r = ric.solve(values)
        assert a.status == c.status == r.status == "solved"
        # convex: the Newton matrices never needed a shift, and had the right inertia
        assert r.info["delta"] == 0.0 and r.info["negative_curvature_iterations"] == 0
        for other in (a, c):
            for name in ("X", "U", "S", "lam_dyn", "lam_x0", "mu_obs", "zeta", "z_lo", "z_hi"):
                np.testing.assert_allclose(getattr(r, name), getattr(other, name), atol=2e-6, rtol=1e-6, err_msg=name)
            if fix:
                np.testing.assert_allclose(r.lam_a, other.lam_a, atol=2e-6, rtol=1e-6)
        np.testing.assert_array_equal(r.U[dead], 0.0)
        if fix:
            np.testing.assert_array_equal(r.U[0], values["a"])
        assert_kkt(ref, values, None, None, r)
        assert abs(objective(ref, values, None, None, r) - objective(ref, values, None, None, a)) <= 1e-7


def test_no_obstacles_and_single_scenario():
    tree = ScenarioTree(1, robust_horizon=0, horizon=4)  # one chain, u_0 not shared
    ref, ric = pair(tree, 0, False)
    values = random_qp(tree, 0, 7, False)
    a, r = ref.solve(values), ric.solve(values)
    assert r.status == "solved"
    np.testing.assert_allclose(r.U, a.U, atol=1e-6)
    assert_kkt(ref, values, None, None, r)


def test_a_jammed_warm_start_restarts_cold():
    """A guess with swapped complementarity (the whole omega on the inactive obstacle rows,
    none on the active ones) blocks the first steps; the run stops after ``jam_window`` short
    steps and restarts from Mehrotra's start, reaching the same solution in fewer iterations
    than the blocked run needs."""
    import dataclasses

    tree = ScenarioTree(3, robust_horizon=1, horizon=3)
    _, ric = pair(tree, 2, False)
    values = random_qp(tree, 2, 5, False)
    sol = ric.solve(values)
    assert sol.status == "solved" and "restart" not in sol.info
    viol = np.einsum("jrc,rc->rj", values["G"].reshape(2, -1, 2), sol.X[:, :2]) + values["g"]
    active = viol - sol.S > -1e-6
    bad = dataclasses.replace(
        sol, mu_obs=np.where(active, 0.0, values["omega"]), zeta=np.where(active, values["omega"], 0.0),
        z_lo=np.where(sol.z_lo > 1e-6, 0.0, 10.0), z_hi=np.where(sol.z_hi > 1e-6, 0.0, 10.0),
    )
    guess = (sol.X + 0.3, sol.U, bad)
    ric.backend.settings = dataclasses.replace(ric.backend.settings, jam_window=0)
    blocked = ric.solve(values, guess=guess)
    ric.backend.settings = dataclasses.replace(ric.backend.settings, jam_window=4)
    restarted = ric.solve(values, guess=guess)
    assert blocked.status == restarted.status == "solved"
    assert "restart" not in blocked.info and restarted.info["restart"] == "jammed"
    assert 0 < restarted.info["warm_iterations"] < restarted.iterations < blocked.iterations
    np.testing.assert_allclose(restarted.X, sol.X, atol=1e-8)
    np.testing.assert_allclose(restarted.U, sol.U, atol=1e-8)


def test_a_guess_near_the_nlps_solution_starts_nearer_complementarity():
    """A guess at the QP's solution whose NLP residual is small is pushed push_scale * r inside
    its bounds, not push: the same solution in fewer iterations; without a residual (or with
    push_scale None) the push is the fixed one."""
    tree = ScenarioTree(3, robust_horizon=1, horizon=4)
    _, ric = pair(tree, 2, False)
    values = random_qp(tree, 2, 3, False)
    sol = ric.solve(values)
    assert sol.status == "solved"
    fixed = ric.solve(values, guess=(sol.X, sol.U, sol))
    near = ric.solve(values, guess=(sol.X, sol.U, sol, 1e-6))
    assert ric.backend._push((sol.X, sol.U, sol, 1e-6)) == pytest.approx(1e-7) and ric.backend._push((sol.X, sol.U, sol)) == ric.backend.settings.push
    assert fixed.status == near.status == "solved"
    assert near.iterations < fixed.iterations
    np.testing.assert_allclose(near.X, sol.X, atol=1e-8)
    ric.backend.settings = RiccatiSettings(push_scale=None)
    assert ric.backend._push((sol.X, sol.U, sol, 1e-6)) == ric.backend.settings.push


def test_riccati_settings_are_checked():
    with pytest.raises(ValueError, match="push_scale"):
        RiccatiSettings(push_scale=0.0)
    with pytest.raises(ValueError, match="jam_window"):
        RiccatiSettings(jam_window=-1)
    with pytest.raises(ValueError, match="jam_step"):
        RiccatiSettings(jam_step=1.5)
    with pytest.raises(ValueError, match="max_iter"):
        RiccatiSettings(max_iter=0)


def test_unsupported_tree_is_a_clear_error():
    tree = ScenarioTree(3, robust_horizon=2, horizon=4)
    with pytest.raises(ValueError, match="robust_horizon=2"):
        RiccatiSubproblem(tree, 1, A_MIN, A_MAX)


# ---------------------------------------------------------------------------- the SQP's own QPs
@pytest.fixture(scope="module")
def sqp_qps():
    """The QPs (values, hessian, pos_diag, fix, guess) of short-horizon SQP solves with this
    backend at a state heading at the first obstacle, exact Hessian (nonconvex blocks)."""
    mission = ts.Mission.paper(0)
    mpc = ts.ScenarioTreeMPC.paper(mission, horizon=5, solver="riccati", sqp=ts.SQPSettings(max_iter=6))
    recorded = []
    original = RiccatiBackend.solve

    def record(self, values, hessian=None, pos_diag=None, tol=None, guess=None):
        recorded.append((dict(values), hessian, pos_diag, self.sub._fix_rows is not None, guess))
        return original(self, values, hessian, pos_diag, tol, guess)

    ob = mission.obstacles[0]
    c, r = ob.center.numpy(), float(ob.radii.max())
    d = c / np.linalg.norm(c)
    p = c - d * (r + 1.5)
    s = torch.tensor([p[0], p[1], float(np.arctan2(d[1], d[0])), 0.8, 0.0, 0.0], dtype=torch.float64)
    RiccatiBackend.solve = record
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            v = mpc.value(s, warm_start=None)
            mpc.q_value(s, v.action.detach())
            mpc.value(mission.start, warm_start=None)
    finally:
        RiccatiBackend.solve = original
    return mpc, recorded


def _distance(res: QPResult, guess) -> float:
    return max(float(np.abs(res.X - guess[0]).max()), float(np.abs(res.U - guess[1]).max()))


def test_sqp_qps_kkt_and_piqp(sqp_qps):
    """On the SQP's own QPs, started from the SQP's guess: a KKT point, and PIQP's unless that
    one is farther from the linearisation point (PIQP also lands at far KKT points of these
    nonconvex QPs; the SQP wants the local one)."""
    mpc, recorded = sqp_qps
    subs = {fix: pair(mpc.tree, len(mpc.obstacles), fix, mpc.nlp.dead_inputs()) for fix in (False, True)}
    solved = 0
    for values, H, pd, fix, guess in recorded:
        ref, ric = subs[fix]
        a, r = ref.solve(values, H, pd), ric.solve(values, H, pd, guess=guess)
        if r.status != "solved":
            continue
        solved += 1
        assert_kkt(ref, values, H, pd, r, tol=1e-6)
        fa, fr = objective(ref, values, H, pd, a), objective(ref, values, H, pd, r)
        if a.status == "solved" and abs(fr - fa) > 1e-6 * max(1.0, abs(fa)):
            assert _distance(r, guess) < _distance(a, guess), (fr, fa, _distance(r, guess), _distance(a, guess))
    assert solved >= 0.8 * len(recorded), (solved, len(recorded))


@pytest.mark.parametrize("convexify", [False, True])
def test_nonconvex_qp_finds_piqps_point_or_fails(sqp_qps, convexify):
    """Curvature blocks scaled up until the QP has negative curvature on the dynamics' null
    space: the backend returns a KKT point of the QP -- PIQP's, or one no farther from the
    SQP's linearisation point (the local one the SQP wants) -- or a failure status."""
    mpc, recorded = sqp_qps
    values, H, pd, fix, guess = next(q for q in recorded if q[1] is not None and not q[3] and q[4] is not None)
    ref, ric = pair(mpc.tree, len(mpc.obstacles), fix, mpc.nlp.dead_inputs(), convexify=convexify)
    outcomes = []
    for scale in (1.0, 30.0, 300.0):
        Hs = H * scale
        a, r = ref.solve(values, Hs, pd), ric.solve(values, Hs, pd)
        outcomes.append((r.status, r.info["negative_curvature_iterations"]))
        if r.status == "solved":
            assert_kkt(ref, values, Hs, pd, r, tol=1e-6)
            assert a.status == "solved"
            same = max(np.abs(r.X - a.X).max(), np.abs(r.U - a.U).max()) <= 1e-3
            assert same or _distance(r, guess) <= _distance(a, guess) + 1e-6, (scale, r.info)
            if convexify:  # a solved point is a local minimiser: no negative pivot left
                assert r.info["final_negative_pivots"] == 0
    # the scaled problems do have negative curvature: the inertia test sees it
    assert any(neg > 0 for _, neg in outcomes), outcomes


def test_sqp_with_riccati_matches_piqp():
    """Values, actions and the envelope gradient dV/dtheta (from the QP's multipliers) as
    with PIQP, cold and warm."""
    mission = ts.Mission.paper(0)
    kw = dict(horizon=8)
    piqp = ts.ScenarioTreeMPC.paper(mission, solver="piqp", **kw)
    ric = ts.ScenarioTreeMPC.paper(mission, solver="riccati", **kw)
    assert piqp.solver == "piqp" and ric.solver == "riccati"
    for m in (piqp, ric):
        m.theta.set_learnable(ts.MPCParameters.PARTS)
    s = mission.start.clone()
    for step in range(2):  # cold, then warm from the shifted solution
        a, b = piqp.value(s), ric.value(s)
        if step == 0:
            grads = []
            for m, sol in ((piqp, a), (ric, b)):
                params = [p for _, p in m.theta.named_parameters()]
                g = torch.autograd.grad(sol.value, params, allow_unused=True, retain_graph=True)
                grads.append(torch.cat([x.reshape(-1) for x in g if x is not None]))
            assert float((grads[0] - grads[1]).norm()) <= 1e-8 * float(grads[0].norm())
        assert a.status == b.status == "converged"
        va, vb = float(a.value.detach()), float(b.value.detach())
        assert abs(va - vb) <= 1e-8 * max(1.0, abs(va))
        np.testing.assert_allclose(b.action.detach().numpy(), a.action.detach().numpy(), atol=1e-6)
        s = s + 0.1
    # the controller's subproblems are the registered backend's, from make_backend
    assert all(isinstance(sub.backend, RiccatiBackend) and isinstance(sub.backend.rescue, PIQPBackend)
               for sub in ric._subproblems.values())


def test_the_mpc_passes_its_riccati_settings_to_its_backends():
    mission = ts.Mission.paper(0)
    settings = RiccatiSettings(max_iter=30, rescue=False)
    mpc = ts.ScenarioTreeMPC.paper(mission, horizon=4, riccati=settings)
    sub = mpc._subproblem(False)
    assert sub.backend.settings is settings and sub.backend.rescue is None
    assert mpc.clone()._subproblem(True).backend.settings is settings
    default = ts.ScenarioTreeMPC.paper(mission, horizon=4)._subproblem(False).backend
    assert default.settings == RiccatiSettings() and isinstance(default.rescue, PIQPBackend)
    with pytest.raises(ValueError, match="riccati"):
        ts.ScenarioTreeMPC.paper(mission, horizon=4, solver="piqp", riccati=settings)
