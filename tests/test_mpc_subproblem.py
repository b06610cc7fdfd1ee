"""The compiled QP: DPP, solver data by parameter mapping, duals in the documented convention."""

import cvxpy as cp
import numpy as np
import pytest
import torch

from torchship.mpc.subproblem import ConvexSubproblem
from torchship.mpc.tree import ScenarioTree
from torchship.vessel import CyberShip2

A_MIN, A_MAX = np.array([-2.0, 0.0, 0.0]), np.array([2.0, 8.0, 8.0])


def _values(sub: ConvexSubproblem, seed: int = 0) -> dict[str, np.ndarray]:
    """A realistic linearisation of the Cybership II along a slow straight rollout."""
    rng = np.random.default_rng(seed)
    ship = CyberShip2()
    N = sub.N
    xb = torch.zeros(sub.nx, 6, dtype=torch.float64)
    xb[:, 3] = 0.5
    xb[:, 0] = torch.arange(sub.nx) % (N + 1) * 0.25
    ub = torch.tensor([0.0, 4.0, 4.0], dtype=torch.float64).repeat(sub.nd, 1)
    xn, A, B = ship.step_jacobian(xb[sub.prev], ub, 0.5)
    c = xn - (A @ xb[sub.prev].unsqueeze(-1)).squeeze(-1) - (B @ ub.unsqueeze(-1)).squeeze(-1)
    W = np.zeros((sub.nx, 6))
    W[:, :2], W[:, 3:] = 1e-2, 1e-3
    G = np.zeros((sub.No * sub.nx, 2))
    G[:, 0] = -0.2 + 0.05 * rng.standard_normal(sub.No * sub.nx)
    return {
        "A": A.reshape(-1, 36).numpy(), "B": B.reshape(-1, 18).numpy(), "c": c.numpy(),
        "W": W, "qx": -2 * W * np.array([30.0, 10.0, 0, 0, 0, 0]),
        "Wu": np.full((sub.nn, 3), 1e-2), "qu": np.zeros((sub.nn, 3)),
        "Lt": np.tile(np.diag([0.3, 0.3, 0, 0, 0, 0]), (sub.M, 1)), "x0": np.array([0, 0, 0, 0.5, 0, 0.0]),
        "G": G, "g": np.full((sub.nx, sub.No), -1.0), "omega": np.full((sub.nx, sub.No), 1e3),
    }


@pytest.fixture(scope="module")
def sub():
    return ConvexSubproblem(ScenarioTree(3, 1, 20), 2, A_MIN, A_MAX)


def test_is_dpp(sub):
    assert sub.problem.is_dcp(dpp=True)


@pytest.mark.parametrize("solver", ["piqp", "clarabel"])
def test_matches_cvxpy_solve(sub, solver):
    vals = _values(sub)
    mine = ConvexSubproblem(sub.tree, 2, A_MIN, A_MAX, solver=solver).solve(vals)
    assert mine.status == "solved"
    for k, v in vals.items():
        sub.params[k].value = v
    sub.problem.solve(cp.CLARABEL, tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
    X, U = sub.variables["X"].value, sub.variables["U"].value
    assert np.abs(mine.X - X).max() < 1e-6
    assert np.abs(mine.U - U).max() < 1e-5
    cons = sub.problem.constraints
    lam = np.stack([cons[r].dual_value for r in range(6)], axis=1)
    assert np.abs(mine.lam_dyn - lam).max() < 1e-6 * max(1.0, np.abs(lam).max())
    assert np.abs(mine.lam_x0 - cons[6].dual_value).max() < 1e-5


def test_duals_satisfy_qp_stationarity(sub):
    """grad f + J^T y = 0 with the documented signs, piece by piece."""
    vals = _values(sub, seed=1)
    r = sub.solve(vals)
    A = vals["A"].reshape(-1, 6, 6)
    B = vals["B"].reshape(-1, 6, 3)
    node = sub.node_of_row
    # linearised dynamics and x0 hold
    pred = np.einsum("nij,nj->ni", A, r.X[sub.prev]) + np.einsum("nij,nj->ni", B, r.U[node]) + vals["c"]
    assert np.abs(r.X[sub.next] - pred).max() < 1e-8
    assert np.abs(r.X[sub.first] - vals["x0"]).max() < 1e-8
    # stationarity in U: 2 Wu u + qu - B^T lam + z_hi - z_lo = 0
    gU = 2 * vals["Wu"] * r.U + vals["qu"] + r.z_hi - r.z_lo
    np.add.at(gU, node, -np.einsum("nji,nj->ni", B, r.lam_dyn))
    assert np.abs(gU).max() < 1e-7
    # stationarity in S: omega - mu - zeta = 0, with mu, zeta >= 0
    assert np.abs(vals["omega"] - r.mu_obs - r.zeta).max() < 1e-6
    assert r.mu_obs.min() > -1e-9 and r.zeta.min() > -1e-9 and r.z_lo.min() > -1e-9


def test_curvature_blocks_enter_P(sub):
    """A PSD block on (x, u) of every row changes the solution exactly as the same term in cvxpy."""
    vals = _values(sub, seed=2)
    H = np.zeros((sub.nd, 9, 9))
    H[:, 6:, 6:] = np.eye(3) * 0.5  # 0.5 u^T H u = 0.25 |u|^2 per row
    with_h = sub.solve(vals, H)
    vals2 = dict(vals)
    Wu = vals["Wu"].copy()
    np.add.at(Wu, sub.node_of_row, 0.25)
    vals2["Wu"] = Wu
    ref = sub.solve(vals2)
    assert np.abs(with_h.U - ref.U).max() < 1e-7


def test_bad_options():
    tree = ScenarioTree(1, 0, 3)
    with pytest.raises(ValueError, match="solver"):
        ConvexSubproblem(tree, 0, A_MIN, A_MAX, solver="gurobi")
    with pytest.raises(ValueError, match="tol"):
        ConvexSubproblem(tree, 0, A_MIN, A_MAX, tol=1.0)
