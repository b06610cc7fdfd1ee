"""torchship.rl.LstdQLearningUpdate: the Gauss-Newton step against its closed form, the replay
buffer's seed and checkpoint, the guards; one end-to-end run with trainer.method: lstdq."""

from __future__ import annotations

import io
import json
import math

import pytest
import torch

from torchship.rl import LstdQLearningUpdate, QLearningUpdate

DT = torch.float64


def _params(sizes=(2, 3), lrs=(0.5, 0.5), seed=0):
    """Parameters in one group each, and an SGD over them."""
    gen = torch.Generator().manual_seed(seed)
    ps = [torch.nn.Parameter(torch.randn(n, generator=gen, dtype=DT)) for n in sizes]
    opt = torch.optim.SGD([{"params": [p], "lr": lr} for p, lr in zip(ps, lrs)])
    return ps, opt


def _transitions(n: int, dim: int, seed: int = 1):
    """Features phi_i (Q_i = phi_i . theta, linear as the MPC's Lagrangian in theta^h) and costs."""
    gen = torch.Generator().manual_seed(seed)
    return torch.randn(n, dim, generator=gen, dtype=DT), 3.0 * torch.randn(n, generator=gen, dtype=DT)


def _q(ps, phi):
    return phi @ torch.cat([p.reshape(-1) for p in ps])


def _feed(upd, ps, phis, costs, v_next=0.0, terminal=True):
    return [upd(c, _q(ps, phi), v_next, terminal=terminal) for phi, c in zip(phis, costs)]


# ---------------------------------------------------------------------- the step
def test_step_is_minus_alpha_ridge_newton_of_the_batch_means():
    """theta <- theta - alpha (mean H + lambda I)^{-1} mean g, H = grad Q grad Q^T, g = -delta grad Q,
    applied by SGD through p.grad at the update_every-th transition."""
    ps, opt = _params()
    theta0 = torch.cat([p.detach().reshape(-1) for p in ps])
    phis, costs = _transitions(7, 5)
    upd = LstdQLearningUpdate(opt, buffer_size=50, batch_size=50, update_every=7, ridge=0.3)
    v_next = 1.25
    res = [upd(c, _q(ps, phi), v_next, terminal=False) for phi, c in zip(phis, costs)]
    assert [r.applied for r in res] == [False] * 6 + [True] and all(r.skipped is None for r in res)
    delta = costs + v_next - phis @ theta0  # all at theta0: nothing moved before the 7th
    assert [r.delta for r in res] == pytest.approx(delta.tolist(), rel=1e-13)
    g = -(phis * delta[:, None]).mean(0)
    H = (phis[:, :, None] * phis[:, None, :]).mean(0)
    expected = theta0 - 0.5 * torch.linalg.solve(H + 0.3 * torch.eye(5, dtype=DT), g)
    torch.testing.assert_close(torch.cat([p.detach().reshape(-1) for p in ps]), expected, rtol=1e-12, atol=1e-14)
    assert upd.counts == {"applied": 1, "solve_failed": 0, "nonfinite_delta": 0, "nonfinite_grad": 0,
                          "no_gradient": 0, "nonfinite_theta": 0, "stored": 7}
    assert res[-1].grad_norm == pytest.approx(abs(float(delta[-1])) * float(phis[-1].norm()))
    assert upd.last_ridge == 0.3 and all(p.grad is None for p in ps)


def test_newton_solves_a_linear_least_squares_td_problem_in_one_step():
    """Q linear in theta and terminal targets: mean 0.5 delta^2 is quadratic, its Gauss-Newton
    curvature exact, so one full step (alpha = 1, lambda -> 0) lands on the least-squares fit."""
    ps, opt = _params(sizes=(4,), lrs=(1.0,))
    phis, costs = _transitions(30, 4, seed=3)
    upd = LstdQLearningUpdate(opt, buffer_size=30, batch_size=30, update_every=30, ridge=1e-12)
    _feed(upd, ps, phis, costs)
    best = torch.linalg.lstsq(phis, costs[:, None]).solution[:, 0]
    torch.testing.assert_close(ps[0].detach(), best, rtol=1e-9, atol=1e-10)
    grad = -(phis * (costs - phis @ ps[0].detach())[:, None]).mean(0)
    assert float(grad.norm()) < 1e-10  # the TD errors' mean gradient vanishes there


def test_the_direction_descends_even_when_the_curvature_is_singular():
    """Fewer transitions than parameters (H of rank 2 in 6 dimensions): the ridge keeps
    H + lambda I positive definite, so g^T d > 0 and the batch's mean 0.5 delta^2 falls."""
    ps, opt = _params(sizes=(6,), lrs=(1e-2,))
    phis, costs = _transitions(2, 6, seed=5)
    upd = LstdQLearningUpdate(opt, buffer_size=10, batch_size=10, update_every=2, ridge=1e-3)
    theta0 = ps[0].detach().clone()
    loss = lambda th: float((0.5 * (costs - phis @ th) ** 2).mean())  # noqa: E731
    _feed(upd, ps, phis, costs)
    g, H = upd.moments(upd.sample())
    d = upd.direction(g, H)
    assert float(torch.linalg.matrix_rank(H)) == 2 and float(g @ d) > 0
    assert loss(ps[0].detach()) < loss(theta0)


def test_a_failing_factorisation_raises_the_ridge():
    """H + lambda I that is singular in floating point (entries 1e20, lambda 1e-30): lambda is
    raised tenfold until the Cholesky factorisation succeeds (Levenberg-Marquardt)."""
    ps, opt = _params(sizes=(2,), lrs=(1.0,))
    upd = LstdQLearningUpdate(opt, ridge=1e-30)
    H = torch.full((2, 2), 1e20, dtype=DT)
    d = upd.direction(torch.tensor([1.0, 1.0], dtype=DT), H)
    assert bool(torch.isfinite(d).all()) and upd.last_ridge > 1e-30


def test_max_step_norm_is_a_trust_region_per_parameter_group():
    ps, opt = _params(sizes=(2, 3), lrs=(1.0, 1.0))
    phis, costs = _transitions(5, 5, seed=2)
    ref_ps, ref_opt = _params(sizes=(2, 3), lrs=(1.0, 1.0))
    ref = LstdQLearningUpdate(ref_opt, batch_size=5, update_every=5, ridge=1e-2)
    upd = LstdQLearningUpdate(opt, batch_size=5, update_every=5, ridge=1e-2, max_step_norm=0.1)
    before = [p.detach().clone() for p in ps]
    _feed(ref, ref_ps, phis, 100.0 * costs)
    res = _feed(upd, ps, phis, 100.0 * costs)
    assert res[-1].applied and res[-1].clipped
    for p, r, b in zip(ps, ref_ps, before):
        step, full = p.detach() - b, r.detach() - b
        assert float(step.norm()) == pytest.approx(min(0.1, float(full.norm())), rel=1e-12)
        torch.testing.assert_close(step / step.norm(), full / full.norm())  # the block's own direction


# ---------------------------------------------------------------------- replay buffer
def _run(seed: int, n: int = 40, upd_kwargs=None, state=None):
    ps, opt = _params(sizes=(3,), lrs=(0.05,))
    upd = LstdQLearningUpdate(opt, buffer_size=16, batch_size=5, update_every=3, ridge=1e-2, seed=seed,
                              **(upd_kwargs or {}))
    if state is not None:
        with torch.no_grad():
            ps[0].copy_(state["theta"])
        opt.load_state_dict(state["optimizer"])
        upd.load_state_dict(state["update"])
    phis, costs = _transitions(n, 3, seed=11)
    return ps, opt, upd, phis, costs


def test_the_buffer_is_bounded_and_its_batches_follow_the_seed():
    runs = {}
    for seed in (4, 4, 5):
        ps, opt, upd, phis, costs = _run(seed)
        draws = []
        for phi, c in zip(phis, costs):
            upd(c, _q(ps, phi), 0.0, terminal=True)
            state = upd.generator.get_state()
            draws.append(upd.sample().tolist())
            upd.generator.set_state(state)
        runs.setdefault(seed, []).append((ps[0].detach().clone(), draws))
        assert len(upd) == 16 and upd.counts["stored"] == 40 and upd.counts["applied"] == 13
    (a, da), (b, db) = runs[4]
    (c, dc), = runs[5]
    assert torch.equal(a, b) and da == db  # same seed, same bits
    assert not torch.equal(a, c) and da != dc
    assert all(len(d) == min(i + 1, 5) and d == sorted(set(d)) for i, d in enumerate(da))


def test_state_dict_round_trip_continues_bit_identically():
    """Buffer, generator, counts and the transitions since the last step survive a torch.save /
    torch.load(weights_only=True) round trip: the resumed learner steps as the uninterrupted one."""
    ps, opt, upd, phis, costs = _run(7)
    _feed(upd, ps, phis[:20], costs[:20])
    assert upd.since_update == 2  # mid-way between two steps
    buf = io.BytesIO()
    torch.save({"theta": ps[0].detach().clone(), "optimizer": opt.state_dict(), "update": upd.state_dict()}, buf)
    _feed(upd, ps, phis[20:], costs[20:])
    buf.seek(0)
    state = torch.load(buf, weights_only=True)
    ps2, opt2, upd2, _, _ = _run(99, state=state)  # another seed: the state's generator wins
    _feed(upd2, ps2, phis[20:], costs[20:])
    assert torch.equal(ps[0].detach(), ps2[0].detach())
    assert upd2.counts == upd.counts and upd2.since_update == upd.since_update
    assert torch.equal(upd2.state_dict()["grads"], upd.state_dict()["grads"])
    assert torch.equal(upd2.generator.get_state(), upd.generator.get_state())
    with pytest.raises(ValueError, match="counts"):
        upd2.load_state_dict({**state["update"], "counts": {"applied": 0}})
    small = LstdQLearningUpdate(opt2, buffer_size=4)
    with pytest.raises(ValueError, match="buffer"):
        small.load_state_dict(state["update"])


# ---------------------------------------------------------------------- guards
@pytest.mark.parametrize("case", ["failed", "nan_delta", "inf_grad", "no_grad", "nan_theta"])
def test_unsafe_transitions_are_skipped_counted_and_leave_theta_alone(case):
    """The guards of QLearningUpdate, with the same skip reasons; a guarded-out transition is not
    stored, a step that makes theta NaN is rolled back (optimiser state too; the transition stays)."""
    theta = torch.nn.Parameter(torch.tensor([1.0, 2.0], dtype=DT))
    opt = torch.optim.SGD([theta], lr=0.1, momentum=0.9)
    upd = LstdQLearningUpdate(opt, update_every=1)
    upd(0.0, (theta * theta).sum(), 0.0)  # a first step: momentum buffers exist
    before, opt_before = theta.detach().clone(), json.dumps(str(opt.state_dict()))
    q, kwargs, cost = (theta * theta).sum(), {}, 1.0
    if case == "failed":
        kwargs["ok"], reason = False, "solve_failed"
    elif case == "nan_delta":
        cost, reason = math.nan, "nonfinite_delta"
    elif case == "inf_grad":
        q, reason = (theta - before[0]).abs().sqrt().sum(), "nonfinite_grad"  # d sqrt(x)/dx = inf at 0
    elif case == "no_grad":
        q, reason = q.detach(), "no_gradient"
    else:
        opt.param_groups[0]["lr"] = math.inf
        reason = "nonfinite_theta"
    ref = QLearningUpdate(torch.optim.SGD([torch.nn.Parameter(theta.detach().clone())], lr=0.1))
    res = upd(cost, q, 0.0, **kwargs)
    assert not res.applied and res.skipped == reason
    assert upd.counts[reason] == 1 and upd.counts["applied"] == 1
    assert upd.counts["stored"] == (2 if case == "nan_theta" else 1) == len(upd)
    assert torch.equal(theta.detach(), before) and bool(torch.isfinite(theta).all())
    if case == "nan_theta":
        opt.param_groups[0]["lr"] = 0.1
    assert json.dumps(str(opt.state_dict())) == opt_before
    assert set(upd.counts) == set(ref.counts) | {"stored"}


def test_bad_arguments_are_errors():
    ps, opt = _params(sizes=(2,), lrs=(0.1,))
    for kwargs, match in [({"buffer_size": 0}, "buffer_size"), ({"batch_size": 1.5}, "batch_size"),
                          ({"update_every": True}, "update_every"), ({"ridge": 0.0}, "ridge"),
                          ({"max_step_norm": -1.0}, "max_step_norm"), ({"gamma": 1.5}, "gamma")]:
        with pytest.raises(ValueError, match=match):
            LstdQLearningUpdate(opt, **kwargs)
    with pytest.raises(ValueError, match="optimizer"):
        LstdQLearningUpdate(ps)  # type: ignore[arg-type]


# ---------------------------------------------------------------------- end to end
@pytest.mark.slow
def test_a_short_lstdq_run_moves_theta_and_resumes_bit_identically(tmp_path, monkeypatch):
    """configs/quick.yaml-sized (horizon 8, short missions, 1 evaluation mission) with
    trainer.method: lstdq: theta^h moves, and a run crashed after its first checkpoint resumes to
    the same summary, steps and theta as an uninterrupted one."""
    from trainers.config import validate_config
    from trainers.run import run_experiment
    from trainers.run_folder import RunFolder

    cfg = validate_config({
        "missions": 2, "mission": {"time_limit": 4.0}, "mpc": {"horizon": 8},
        "theta": {"theta_h": 3.0},
        "optimizer": {"name": "sgd", "lr": {"theta_h": 0.2, "terminal": 0.2},
                      "schedule": {"kind": "exponential", "gamma": 0.5}},
        "exploration": {"kind": "gaussian"},
        "trainer": {"method": "lstdq", "lstd": {"buffer_size": 12, "batch_size": 6, "update_every": 2}},
        "evaluation": {"missions": 1, "workers": 1},
    })
    ref = tmp_path / "ref"
    summary = run_experiment(cfg, ref, progress=False, figures=False)
    assert summary["updates"]["applied"] >= 4 and summary["updates"]["stored"] >= 8
    assert summary["theta_h_final"] != summary["theta_h_initial"]
    ckpt = RunFolder(ref).load_checkpoint(RunFolder(ref).latest_checkpoint())
    assert ckpt["update"]["grads"].shape[0] == min(12, summary["updates"]["stored"])
    assert [g["lr"] for g in ckpt["optimizer"]["param_groups"]] == [0.05, 0.05]  # 0.2 * 0.5^2 after 2 missions

    from test_trainer import resume_after_crash_matches

    out = tmp_path / "crashed"
    resume_after_crash_matches(cfg, ref, out, monkeypatch, step=3)
    a = RunFolder(ref).load_checkpoint(RunFolder(ref).latest_checkpoint())
    b = RunFolder(out).load_checkpoint(RunFolder(out).latest_checkpoint())
    assert all(torch.equal(a["theta"][k], b["theta"][k]) for k in a["theta"])
    assert torch.equal(a["update"]["grads"], b["update"]["grads"]) and a["lr_scheduler"] == b["lr_scheduler"]
