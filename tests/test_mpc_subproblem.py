"""The compiled QP: DPP, solver data by parameter mapping, duals in the documented convention."""

import cvxpy as cp
import numpy as np
import pytest
import scipy.sparse as sp
import torch

from torchship.mpc.subproblem import QPSubproblem
from torchship.mpc.tree import ScenarioTree
from torchship.vessel import CyberShip2

A_MIN, A_MAX = np.array([-2.0, 0.0, 0.0]), np.array([2.0, 8.0, 8.0])


def _values(sub: QPSubproblem, seed: int = 0) -> dict[str, np.ndarray]:
    """A realistic linearisation of the Cybership II along a slow straight rollout."""
    rng = np.random.default_rng(seed)
    ship = CyberShip2()
    N = sub.N
    xb = torch.zeros(sub.nx, 6, dtype=torch.float64)
    xb[:, 3] = 0.5
    xb[:, 0] = torch.arange(sub.nx) % (N + 1) * 0.25
    ub = torch.tensor([0.0, 4.0, 4.0], dtype=torch.float64).repeat(sub.nd, 1)
    xn, A, B = ship.step_jacobian(xb[sub.rows.prev], ub, 0.5)
    c = xn - (A @ xb[sub.rows.prev].unsqueeze(-1)).squeeze(-1) - (B @ ub.unsqueeze(-1)).squeeze(-1)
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
    return QPSubproblem(ScenarioTree(3, 1, 20), 2, A_MIN, A_MAX)


def test_is_dpp(sub):
    assert sub.problem.is_dcp(dpp=True)


@pytest.mark.parametrize("solver", ["piqp", "clarabel"])
def test_matches_cvxpy_solve(sub, solver):
    vals = _values(sub)
    mine = QPSubproblem(sub.tree, 2, A_MIN, A_MAX, solver=solver).solve(vals)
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
    node = sub.rows.node_of_step
    # linearised dynamics and x0 hold
    pred = np.einsum("nij,nj->ni", A, r.X[sub.rows.prev]) + np.einsum("nij,nj->ni", B, r.U[node]) + vals["c"]
    assert np.abs(r.X[sub.rows.next] - pred).max() < 1e-8
    assert np.abs(r.X[sub.rows.first] - vals["x0"]).max() < 1e-8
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
    np.add.at(Wu, sub.rows.node_of_step, 0.25)
    vals2["Wu"] = Wu
    ref = sub.solve(vals2)
    assert np.abs(with_h.U - ref.U).max() < 1e-7


def test_bad_options():
    tree = ScenarioTree(1, 0, 3)
    with pytest.raises(ValueError, match="solver"):
        QPSubproblem(tree, 0, A_MIN, A_MAX, solver="gurobi")
    with pytest.raises(ValueError, match="tol"):
        QPSubproblem(tree, 0, A_MIN, A_MAX, tol=1.0)


# =========================================================================== direct data map
def _random_call(sub: QPSubproblem, seed: int):
    """Random values of every parameter (right signs), random curvature blocks and diagonal."""
    rng = np.random.default_rng(seed)
    vals = {}
    for name, p in sub.params.items():
        v = rng.standard_normal(p.shape)
        vals[name] = np.abs(v) if name in ("W", "Wu", "omega") else v
    H = rng.standard_normal((sub.nd, 9, 9))
    return vals, H + H.transpose(0, 2, 1), rng.standard_normal((sub.nx, 2))


def _cvxpy_canonical(sub: QPSubproblem, vals):
    """cvxpy's own canonical data through apply_parameters: (P full, q, A_eq, b, G, h) with
    A x + b in K split into A_eq x = b and G x <= h."""
    prog = sub._prog
    P, q, _, A, b = prog.apply_parameters({sub.params[k].id: v for k, v in vals.items()}, quad_obj=True)
    A = sp.csr_matrix(A)
    return sp.csr_matrix(P), q, A[: sub.n_eq], -b[: sub.n_eq], -A[sub.n_eq :], b[sub.n_eq :]


def _scatter_blocks(sub: QPSubproblem, H, D) -> np.ndarray:
    """0.5 z^T K z of the curvature blocks and the position diagonal as a dense symmetric K."""
    K = np.zeros((sub.n_var, sub.n_var))
    cols9 = np.concatenate((sub._xcol[sub.rows.prev], sub._ucol[sub.rows.node_of_step]), axis=1)
    for row in range(sub.nd):
        K[np.ix_(cols9[row], cols9[row])] += H[row]
    for i in range(2):
        K[sub._xcol[:, i], sub._xcol[:, i]] += D[:, i]
    return K


@pytest.mark.parametrize("fix", [False, True])
@pytest.mark.parametrize("seed", [0, 1])
def test_direct_data_equals_cvxpy_canonical_data(fix, seed):
    """The direct map (one compiled product from the structured values) writes exactly cvxpy's
    canonical data (apply_parameters) plus the curvature blocks, and the reference path's."""
    tree = ScenarioTree(3, 1, 6)
    dead = np.zeros((tree.num_nodes, 3), dtype=bool)
    dead[-1, 1] = True
    sub = QPSubproblem(tree, 2, A_MIN, A_MAX, fix_first_input=fix, dead_inputs=dead)
    vals, H, D = _random_call(sub, seed)
    d = sub.canonical
    d.fill(vals, H, D)
    n = sub.n_var
    P = sp.csc_matrix((d.P_data, d.P_indices, d.P_indptr), shape=(n, n)).toarray()
    A = sp.csc_matrix((d.A_data, d.A_indices, d.A_indptr), shape=d.A_shape).toarray()
    G = sp.csc_matrix((d.G_data, d.G_indices, d.G_indptr), shape=d.G_shape).toarray()
    Pc, qc, Ac, bc, Gc, hc = _cvxpy_canonical(sub, vals)
    Pfull = Pc.toarray() + _scatter_blocks(sub, H, D)
    tol = 1e-14 * max(1.0, np.abs(Pfull).max())
    assert np.abs(P - np.triu(Pfull)).max() <= tol
    assert np.abs(np.tril(P, -1)).max() == 0.0  # upper triangle only
    for got, ref in ((d.q, qc), (A, Ac.toarray()), (d.b, bc), (G, Gc.toarray()), (d.h, hc)):
        assert got.shape == ref.shape
        assert np.abs(got - ref).max() <= 1e-14 * max(1.0, np.abs(ref).max())
    # and the reference path (cvxpy's product, same patterns) entry by entry
    Pr, qr, Ar, br, Gr, hr = sub.reference_data(vals, H, D)
    assert np.array_equal(Pr.indices, d.P_indices) and np.array_equal(Ar.indices, d.A_indices)
    assert np.array_equal(Gr.indptr, d.G_indptr)
    for got, ref in ((d.P_data, Pr.data), (d.q, qr), (d.A_data, Ar.data), (d.b, br), (d.G_data, Gr.data), (d.h, hr)):
        assert np.abs(got - ref).max() <= 1e-14 * max(1.0, np.abs(ref).max())
    # no curvature: the blocks' entries are zeros of the pattern
    d.fill(vals, None, None)
    assert np.abs(sp.csc_matrix((d.P_data, d.P_indices, d.P_indptr), shape=(n, n)).toarray()
                  - np.triu(Pc.toarray())).max() <= 1e-14 * max(1.0, np.abs(Pc).max())


def test_direct_data_feeds_the_backends_matrices(sub):
    """The backends' matrices are views of the map's buffer: a fill is all an update needs."""
    P, A, G = sub.canonical.matrices()
    vals, H, D = _random_call(sub, 3)
    sub.canonical.fill(vals, H, D)
    Pr, _, Ar, _, Gr, _ = sub.reference_data(vals, H, D)
    assert np.abs(P.data - Pr.data).max() <= 1e-13 * np.abs(Pr.data).max()
    assert np.abs(A.toarray() - Ar.toarray()).max() <= 1e-14 * np.abs(Ar.data).max()
    assert np.abs(G.toarray() - Gr.toarray()).max() <= 1e-14 * max(1.0, np.abs(Gr.data).max())


def test_direct_data_rejects_wrong_values(sub):
    vals, H, D = _random_call(sub, 4)
    with pytest.raises(ValueError, match="exactly the parameters"):
        sub.canonical.fill({k: v for k, v in vals.items() if k != "qx"}, H, D)
    with pytest.raises(ValueError, match="exactly the parameters"):
        sub.canonical.fill({**vals, "a": np.zeros(3)}, H, D)
    with pytest.raises(ValueError, match="values\\['c'\\] must have shape"):
        sub.canonical.fill({**vals, "c": np.zeros((3, 6))}, H, D)
    with pytest.raises(ValueError, match="hessian"):
        sub.canonical.fill(vals, H[:-1], D)


@pytest.mark.parametrize("solver", ["piqp", "clarabel"])
def test_backends_solve_the_reference_data(sub, solver):
    """Each backend's solution equals a fresh solve of the reference path's data with the
    solver called directly (PIQP: bit for bit; the same data and set-up)."""
    vals = _values(sub, seed=5)
    H = np.zeros((sub.nd, 9, 9))
    H[:, 6:, 6:] = 0.1 * np.eye(3)
    mine = QPSubproblem(sub.tree, 2, A_MIN, A_MAX, solver=solver)
    got = mine.solve(vals, H)
    assert got.status == "solved"
    P, q, A, b, G, h = mine.reference_data(vals, H)
    if solver == "piqp":
        import piqp

        ref = piqp.SparseSolver()
        ref.settings.check_duality_gap, ref.settings.verbose, ref.settings.max_iter = True, False, mine.max_iter
        ref.setup(P=P, c=q, A=A, b=b, G=G, h_u=h, x_l=mine._lb, x_u=mine._ub)
        s = ref.settings
        s.eps_abs = s.eps_rel = s.eps_duality_gap_abs = s.eps_duality_gap_rel = mine.tol
        ref.solve()
        x = np.asarray(ref.result.x)
        assert np.array_equal(got.X, x[mine._xcol]) and np.array_equal(got.U, x[mine._ucol])
        assert np.array_equal(got.lam_dyn, np.asarray(ref.result.y)[mine._dyn_rows])
    else:
        # against PIQP's solution of the same QP
        other = QPSubproblem(sub.tree, 2, A_MIN, A_MAX, solver="piqp").solve(vals, H)
        assert np.abs(got.X - other.X).max() < 1e-6 and np.abs(got.lam_dyn - other.lam_dyn).max() < 1e-5


def test_a_subproblem_copy_solves_like_a_fresh_compilation_and_keeps_its_own_data():
    """QPSubproblem.copy shares the compiled structure, not the data buffers or the solver: a
    copy's solve equals the original's bit for bit, and filling one leaves the other's data."""
    for solver in ("riccati", "piqp"):
        sub = QPSubproblem(ScenarioTree(3, 1, 20), 2, A_MIN, A_MAX, solver=solver, tol=1e-9)
        twin = sub.copy()
        assert twin.canonical is not sub.canonical and twin.backend is not sub.backend
        values = _values(sub, seed=3)
        a, b = sub.solve(values), twin.solve(values)
        assert a.status == b.status == "solved"
        assert np.array_equal(a.X, b.X) and np.array_equal(a.U, b.U) and np.array_equal(a.lam_dyn, b.lam_dyn)
        before = sub.canonical.G_data.copy()  # the obstacle rows: _values' seed draws them
        twin.canonical.fill(_values(sub, seed=4), None, None)
        assert np.array_equal(sub.canonical.G_data, before) and not np.array_equal(twin.canonical.G_data, before)
