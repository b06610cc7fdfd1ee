"""torchship.rl.spsa: the estimate against the true gradient of known functions, tied
coordinates, the projection, the guarded step, checkpoints; and SPSA behind the trainer."""

from __future__ import annotations

import math

import pytest
import torch

from torchship.rl import SPSAUpdate

DT = torch.float64
STEP_TAG = "step/cost"  # a scalar TensorBoardLogger writes at every step


def _learner(values, sizes, lr=0.1, seed=0, project=None, **kw):
    """An SPSA learner over one parameter ``x`` (SGD, so the step is -lr * the estimate)."""
    x = torch.nn.Parameter(torch.tensor(values, dtype=DT))
    opt = torch.optim.SGD([x], lr=lr)
    return x, SPSAUpdate(opt, {"x": x}, {"x": sizes}, project=project, seed=seed, **kw)


def _pair(upd, x, J):
    """One SPSA step with J evaluated at the pair the learner draws; returns the result and
    the two points."""
    plus, minus = upd.perturb()
    return upd(J(plus["x"]), J(minus["x"])), plus["x"], minus["x"]


def test_one_coordinate_gives_the_central_difference_exactly_and_sgd_steps_by_it():
    """J quadratic: the central difference is its derivative exactly, and SGD moves x by -lr times it."""
    x, upd = _learner([2.0], 0.5, lr=0.1)
    J = lambda v: float(3.0 * (v[0] - 0.5) ** 2 + 7.0)  # noqa: E731
    x0 = x.detach().clone()
    res, plus, minus = _pair(upd, x, J)
    assert res.applied and upd.counts["applied"] == 1
    assert abs(float(plus[0] - minus[0])) == pytest.approx(1.0)  # 2 c
    grad = 6.0 * (2.0 - 0.5)
    torch.testing.assert_close(x.detach(), x0 - 0.1 * grad, rtol=0, atol=1e-12)
    assert res.delta == pytest.approx(J(plus) - J(minus)) and res.grad_norm == pytest.approx(grad)


def test_the_estimate_averages_to_the_gradient_in_several_coordinates():
    """E[(J+ - J-) / (2 c Delta_i)] = dJ/du_i for a quadratic J in three coordinates (the other
    coordinates' terms, Delta_j / Delta_i times their derivatives, average out).  The estimate is
    read off the step: SGD with lr 1 moves x by minus it, and x is put back after each pair."""
    A = torch.tensor([[2.0, 0.3, 0.0], [0.3, 1.0, -0.2], [0.0, -0.2, 4.0]], dtype=DT)
    b = torch.tensor([1.0, -2.0, 0.5], dtype=DT)
    J = lambda v: float(0.5 * v @ A @ v + b @ v)  # noqa: E731
    x, upd = _learner([0.4, -0.3, 1.2], [0.1, 0.2, 0.05], lr=1.0)
    x0 = x.detach().clone()
    true = A @ x0 + b
    est = []
    for _ in range(4000):
        assert _pair(upd, x, J)[0].applied
        est.append(x0 - x.detach())
        with torch.no_grad():
            x.copy_(x0)
    est = torch.stack(est)
    # each coordinate's estimate is unbiased; its spread is that of the others' terms
    sem = est.std(dim=0) / math.sqrt(len(est))
    assert bool(((est.mean(dim=0) - true).abs() < 5 * sem).all()), (est.mean(dim=0), true, sem)
    assert bool((est.std(dim=0) > 0.1).all())  # not the exact gradient: the other coordinates' terms are in it


def test_a_size_of_smaller_shape_ties_the_coordinates_it_broadcasts_over():
    """sizes [1, 2] on a [3, 2] parameter: one sign per column, shared by the rows; every entry
    of a column gets its coordinate's estimate, so equal rows stay equal."""
    x, upd = _learner([[1.0, 2.0]] * 3, [[0.2, 0.0]], lr=0.5)
    J = lambda v: float(v[:, 0].sum() ** 2 + v[:, 1].sum())  # noqa: E731
    res, plus, minus = _pair(upd, x, J)
    assert res.applied
    assert bool((plus[:, 0] == plus[0, 0]).all()) and bool((plus[:, 1] == 2.0).all())  # column 1 not perturbed
    moved = x.detach()
    assert bool((moved[:, 0] == moved[0, 0]).all()) and bool((moved[:, 1] == 2.0).all())
    # the tied coordinate u (x[:, 0] = u): J = (3u)^2, the central difference is exactly 18 u
    assert float(moved[0, 0]) == pytest.approx(1.0 - 0.5 * 18.0 * 1.0)


def test_the_projection_clips_a_point_and_the_estimate_uses_the_actual_spread():
    """x = 0.2 with c = 0.5 and x >= 0: the point at x - 0.5 is projected to 0, so the spread
    is 0.7, not 1, and the estimate divides by it."""
    x, upd = _learner([0.2], 0.5, lr=1.0, project=lambda: x.data.clamp_(min=0.0))
    J = lambda v: float(v[0])  # noqa: E731  slope 1
    res, plus, minus = _pair(upd, x, J)
    assert sorted([float(plus[0]), float(minus[0])]) == pytest.approx([0.0, 0.7])
    assert res.grad_norm == pytest.approx(1.0)  # (0.7 - 0) / 0.7 either way round
    assert float(x.detach()) == 0.0  # 0.2 - 1.0, projected


def test_a_tied_coordinate_clipped_in_some_entries_stays_tied():
    """Entries 0.2 and 2.0 tied by a scalar size 0.5, projected onto x >= 0: the point below
    clips only the first, the coordinate's spread is the unclipped 1.0, and both entries take
    the same step."""
    x, upd = _learner([0.2, 2.0], 0.5, lr=0.1, project=lambda: x.data.clamp_(min=0.0))
    J = lambda v: float(v.sum())  # noqa: E731
    x0 = x.detach().clone()
    res, plus, minus = _pair(upd, x, J)
    assert res.applied
    step = x0 - x.detach()
    assert float(step[0]) == pytest.approx(float(step[1]), abs=1e-14) and float(step[1]) != 0.0
    assert float(step[1]) == pytest.approx(0.1 * (J(plus) - J(minus)) / float((plus - minus)[1]))


def test_spsa_with_sgd_converges_on_a_quadratic():
    x, upd = _learner([3.0, 3.0, 10.0], [0.3, 0.3, 1.0], lr=0.05, seed=3)
    target = torch.tensor([0.5, 1.0, 20.0], dtype=DT)
    scale = torch.tensor([1.0, 1.0, 0.1], dtype=DT)
    J = lambda v: float((scale * (v - target) ** 2).sum())  # noqa: E731
    for _ in range(300):
        _pair(upd, x, J)
    torch.testing.assert_close(x.detach()[:2], target[:2], rtol=0, atol=0.05)
    assert abs(float(x.detach()[2]) - 20.0) < 1.0


@pytest.mark.parametrize("j_plus", [math.nan, math.inf])
def test_a_nonfinite_cost_changes_nothing(j_plus):
    x, upd = _learner([1.0, 2.0], 0.1)
    x0 = x.detach().clone()
    upd.perturb()
    res = upd(j_plus, 1.0)
    assert not res.applied and res.skipped == "nonfinite_cost" and upd.counts["nonfinite_cost"] == 1
    assert torch.equal(x.detach(), x0)


def test_a_step_that_makes_theta_nonfinite_is_rolled_back():
    x, upd = _learner([1.0], 0.1, lr=1e308)
    x0 = x.detach().clone()
    upd.perturb()
    res = upd(1e300, -1e300)
    assert res.skipped == "nonfinite_theta" and torch.equal(x.detach(), x0)


def test_an_estimate_that_overflows_changes_nothing():
    x, upd = _learner([0.0], 1e-300, lr=1.0)
    x0 = x.detach().clone()
    upd.perturb()
    res = upd(1e300, -1e300)  # 2e300 / +-2e-300
    assert res.skipped == "nonfinite_estimate" and upd.counts["nonfinite_estimate"] == 1
    assert torch.equal(x.detach(), x0)


def test_update_needs_a_pair_and_the_live_theta_is_untouched_by_perturb():
    x, upd = _learner([1.0, 2.0], 0.1)
    with pytest.raises(RuntimeError, match="perturb"):
        upd(1.0, 2.0)
    x0 = x.detach().clone()
    upd.perturb()
    assert torch.equal(x.detach(), x0)
    upd(1.0, 2.0)
    with pytest.raises(RuntimeError, match="perturb"):  # one update per pair
        upd(1.0, 2.0)


def test_state_dict_round_trip_continues_bit_identically():
    J = lambda v: float((v ** 2).sum())  # noqa: E731
    x, upd = _learner([1.0, -1.0, 0.5], 0.2, seed=11)
    for _ in range(3):
        _pair(upd, x, J)
    state, theta = upd.state_dict(), x.detach().clone()
    ref = [_pair(upd, x, J)[1] for _ in range(3)]
    y, other = _learner(theta.tolist(), 0.2, seed=99)
    other.load_state_dict(state)
    assert other.counts == state["counts"]
    again = [_pair(other, y, J)[1] for _ in range(3)]
    assert all(torch.equal(a, b) for a, b in zip(ref, again))
    with pytest.raises(ValueError, match="counts"):
        other.load_state_dict({"counts": {"applied": 1}, "generator": state["generator"]})


def test_the_perturbation_shrinks_by_spalls_gain_sequence():
    """The k-th pair (applied or skipped) is perturbed by c / (k + 1)^decay; the count is in the
    checkpoint, so a resumed learner continues the sequence."""
    J = lambda v: float((v ** 2).sum())  # noqa: E731
    x, upd = _learner([3.0], 0.5, decay=0.5)
    spreads = []
    for k in range(5):
        plus, minus = upd.perturb()
        spreads.append(abs(float(plus["x"][0] - minus["x"][0])))
        upd(J(plus["x"]), math.nan if k == 2 else J(minus["x"]))  # the third pair is skipped
    assert upd.counts["applied"] == 4 and upd.counts["nonfinite_cost"] == 1
    assert spreads == pytest.approx([2 * 0.5 * (k + 1) ** -0.5 for k in range(5)], rel=1e-12)
    _, other = _learner([3.0], 0.5, decay=0.5)
    other.load_state_dict(upd.state_dict())
    assert other.gain == pytest.approx(6 ** -0.5) == upd.gain
    _, constant = _learner([3.0], 0.5)
    for _ in range(3):
        constant(*(J(p["x"]) for p in constant.perturb()))
    assert constant.gain == 1.0  # decay 0: c throughout
    with pytest.raises(ValueError, match="decay"):
        _learner([3.0], 0.5, decay=-0.1)


def test_bad_arguments_name_the_argument():
    x = torch.nn.Parameter(torch.ones(3, 2, dtype=DT))
    frozen = torch.ones(2, dtype=DT)
    opt = torch.optim.SGD([x], lr=0.1)
    params = {"x": x, "frozen": frozen}
    with pytest.raises(ValueError, match=r"sizes\['y'\]: no parameter"):
        SPSAUpdate(opt, params, {"y": 0.1})
    with pytest.raises(ValueError, match=r"sizes\['frozen'\]: frozen is not learned"):
        SPSAUpdate(opt, params, {"frozen": 0.1})
    with pytest.raises(ValueError, match=r">= 0"):
        SPSAUpdate(opt, params, {"x": -0.1})
    with pytest.raises(ValueError, match="not broadcastable"):
        SPSAUpdate(opt, params, {"x": [0.1, 0.1, 0.1]})
    with pytest.raises(ValueError, match="larger than"):
        SPSAUpdate(opt, params, {"x": [[[0.1, 0.1]]] * 2})
    with pytest.raises(ValueError, match="at least one"):
        SPSAUpdate(opt, params, {"x": 0.0})
    with pytest.raises(ValueError, match="max_grad_norm"):
        SPSAUpdate(opt, params, {"x": 0.1}, max_grad_norm=0.0)


# ---------------------------------------------------------------------- behind the trainer
def _spsa_config(**changes):
    from trainers.config import validate_config

    return validate_config({
        "missions": 2, "mission": {"time_limit": 6.0}, "mpc": {"horizon": 8},
        "theta": {"theta_h": 1.0},
        "optimizer": {"name": "sgd", "lr": {"theta_h": 1e-3, "terminal": 1e-3}, "max_grad_norm": None},
        "trainer": {"method": "spsa"}, "evaluation": {"missions": 1, "workers": 1}, **changes,
    })


def test_a_spsa_mission_is_two_rollouts_learning_off_and_one_step():
    """Each training mission runs at theta+ and theta- (evaluation closed loops: no Q solve, no
    exploration), theta takes the step -lr (J+ - J-) / (theta+ - theta-) on the perturbed
    coordinates (one theta^h for all obstacles and scenarios, and the nominal c), and the
    record says both rollouts' costs."""
    from trainers.build import build_trainer

    cfg = _spsa_config(missions=1)
    trainer, _ = build_trainer(cfg)
    th = trainer.mpc.theta
    h0, c0 = th.theta_h.detach().clone(), th.terminal_cost.distance_weights.detach().clone()
    w0 = th.terminal_cost.weights.detach().clone()
    probe = build_trainer(cfg)[0].update  # the same seed: the same pair
    plus, minus = probe.perturb()
    (rec,) = trainer.train()
    assert rec.solves["q"] == 0 and all(s.phase in ("eval", "terminal") for s in rec.steps)
    assert all(s.action == s.policy_action for s in rec.steps)
    # the record is the theta+ rollout's; the paired one is the same mission at theta-
    evaluated = [trainer.evaluate([trainer.missions[0]], {**th.state_dict(), **p})[0] for p in (plus, minus)]
    assert rec.cost == evaluated[0].cost and rec.paired["cost"] == evaluated[1].cost
    assert rec.paired["seed"] == rec.mission["seed"] and rec.paired["steps"] == evaluated[1].num_steps
    assert rec.updates["applied"] == 1
    diff = evaluated[0].cost - evaluated[1].cost
    dh = plus["theta_h"] - minus["theta_h"]
    dc = plus["terminal_cost.distance_weights"] - minus["terminal_cost.distance_weights"]
    assert bool((dh == dh[0, 0]).all()) and float(dh[0, 0].abs()) == 2.0  # one sign for all, c = 1
    assert float(dc[0].abs()) == 10.0 and bool((dc[1:] == 0).all())
    torch.testing.assert_close(th.theta_h.detach(), (h0 - 1e-3 * diff / dh).clamp(min=0.0), rtol=0, atol=1e-12)
    c_new = c0.clone()
    c_new[0] -= 1e-3 * diff / dc[0]
    torch.testing.assert_close(th.terminal_cost.distance_weights.detach(), c_new, rtol=0, atol=1e-12)
    assert torch.equal(th.terminal_cost.weights.detach(), w0)  # learned but not perturbed: no step
    assert rec.theta_end["theta_h"] == th.theta_h.detach().tolist()
    assert all(st.theta_h == h0.tolist() for st in rec.steps)  # the theta the pair is centred on


def test_spsa_options_are_checked():
    from trainers.build import build_trainer
    from trainers.config import ConfigError, validate_config

    for bad in (-1.0, "1", [True, False, 0.0], [[1.0, 2.0], [3.0]], float("nan")):
        with pytest.raises(ConfigError, match=r"trainer\.spsa\.perturbation\.theta_h: must be a number or a \(nested\) list"):
            validate_config({"trainer": {"spsa": {"perturbation": {"theta_h": bad}}}})
    with pytest.raises(ConfigError, match=r"trainer\.spsa\.perturbation: must be a non-empty table"):
        validate_config({"trainer": {"spsa": {"perturbation": {}}}})
    with pytest.raises(ConfigError, match=r"^trainer\.spsa\.perturbation\.speed: no parameter of that name") as err:
        build_trainer(_spsa_config(trainer={"method": "spsa", "spsa": {"perturbation": {"speed": 1.0}}}))
    assert "theta.learn" not in str(err.value)
    with pytest.raises(ConfigError, match=r"^trainer\.spsa\.perturbation\.omega: omega is not learned .*theta\.learn"):
        build_trainer(_spsa_config(trainer={"method": "spsa", "spsa": {"perturbation": {"omega": 1.0}}}))
    with pytest.raises(ConfigError, match=r"trainer\.spsa\.decay: must be a number >= 0"):
        validate_config({"trainer": {"spsa": {"decay": -0.3}}})
    for bad in ([0.9], [0.9, 1.0], "0.9", [True, 0.9], [0.5, float("nan")]):
        with pytest.raises(ConfigError, match=r"optimizer\.betas: must be two numbers, each >= 0 and < 1"):
            validate_config({"optimizer": {"betas": bad}})
    adam = build_trainer(_spsa_config(optimizer={"name": "adam", "lr": 0.1, "betas": [0.5, 0.99]}))[0].optimizer
    assert isinstance(adam, torch.optim.Adam) and adam.defaults["betas"] == (0.5, 0.99)
    assert build_trainer(_spsa_config())[0].update.decay == 0.3  # the configuration's default
    with pytest.raises(ConfigError, match=r"^trainer\.spsa\.perturbation\.theta_h: .*not broadcastable"):
        build_trainer(_spsa_config(trainer={"method": "spsa", "spsa": {"perturbation": {"theta_h": [1.0, 1.0, 1.0]}}}))


@pytest.mark.slow
def test_a_spsa_run_resumes_bit_identically(tmp_path, monkeypatch):
    """torchship-train with trainer.method: spsa; a crash in mission 2's first rollout and the
    resume give the uninterrupted run's every number (the signs' generator is checkpointed)."""
    from test_trainer import resume_after_crash_matches

    from trainers.run import run_experiment
    from trainers.run_folder import RunFolder

    cfg = _spsa_config()
    ref = run_experiment(cfg, tmp_path / "ref", progress=False, figures=False)
    assert ref["updates"]["applied"] == 2 and ref["solves"]["q"] == 0
    assert ref["theta_h_final"] != ref["theta_h_initial"]
    assert len(ref["paired_costs"]) == 2 and ref["paired_costs"] != ref["mission_costs"]
    steps = sum(ref["mission_steps"]) + sum(ref["paired_steps"])
    assert sum(ref["solves"].values()) >= steps  # both rollouts' solves
    resume_after_crash_matches(cfg, tmp_path / "ref", tmp_path / "crashed", monkeypatch, step=3)
    a, b = RunFolder(tmp_path / "ref"), RunFolder(tmp_path / "crashed")
    assert _tensorboard_steps(a.tb) == _tensorboard_steps(b.tb) == list(range(steps))


def _tensorboard_steps(log_dir) -> list[int]:
    """The global steps of the per-step scalar "J/step" in a run's TensorBoard events, in order."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(log_dir))
    acc.Reload()
    return sorted(e.step for e in acc.Scalars(STEP_TAG))


def test_the_progress_bar_shows_each_rollout_of_a_paired_mission(capsys):
    """Two starts (theta+, theta-) and one end per paired mission: each rollout gets its own
    labelled bar, and the first is closed when the second starts."""
    from types import SimpleNamespace

    import torchship as ts
    from trainers.callbacks import ProgressBar

    mission = ts.Mission.paper(0)
    bar = ProgressBar(total=2)
    paired = SimpleNamespace(paired=True)
    bar.on_mission_start(paired, 0, mission)
    first = bar.bar
    assert first.desc.endswith("1/2 theta+")
    bar.on_mission_start(paired, 0, mission)
    assert first.disable  # closed: tqdm disables a bar it has closed
    assert bar.bar is not first and bar.bar.desc.endswith("1/2 theta-")
    bar.close()
    bar.on_mission_start(SimpleNamespace(paired=False), 1, mission)
    assert bar.bar.desc.endswith("mission 2/2")
    bar.close()
    assert "theta+" in capsys.readouterr().err
