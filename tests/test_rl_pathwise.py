"""The pathwise learner: its window gradient against central finite differences of the closed
loop's window cost (the MPC's sensitivities in s and theta, the plant's Jacobians and L's
gradient chained over the window), the critic's LSTD fit, the tied coordinates and the guards."""

import math

import pytest
import torch

from torchship.rl import PathwiseUpdate, StateCritic
from trainers.build import build_trainer
from trainers.config import validate_config

DT = torch.float64


class FrozenCritic(StateCritic):
    """A critic whose weights stay as set: the finite differences' windows see the same tail."""

    def fit(self) -> torch.Tensor:
        return self.weights


def _trainer(theta_h: float, c0: float, window: int = 8, observer: str = "none"):
    cfg = validate_config({
        "missions": 1, "mission": {"time_limit": 20.0}, "mpc": {"horizon": 8, "kkt_tol": 1e-10, "qp_tol": 1e-12,
                                                               "max_iter": 200},
        "theta": {"theta_h": theta_h, "terminal_distance_weights": [c0, 1.0, 1.0]},
        "optimizer": {"name": "sgd", "lr": 1e-9}, "exploration": {"kind": "none"},
        "trainer": {"method": "pathwise", "observer": observer,
                    "pathwise": {"window": window, "features": ["distance"]}},
        "evaluation": {"missions": 0},
    })
    trainer, _ = build_trainer(cfg)
    critic = FrozenCritic(["distance"])
    critic.weights = torch.tensor([0.0, 40.0], dtype=DT)
    trainer.update.critic = critic
    return trainer


class _Stop(Exception):
    pass


class _OneWindow(PathwiseUpdate):
    """Stops the mission after its first window's step (the gradient then on the learner)."""

    def __call__(self, *args, **kwargs):
        super().__call__(*args, **kwargs)
        raise _Stop


def _first_window(theta_h: float, c0: float) -> tuple[float, dict[str, torch.Tensor]]:
    """J_K and dJ_K/dtheta of the mission's first window."""
    trainer = _trainer(theta_h, c0)
    trainer.update.__class__ = _OneWindow
    with pytest.raises(_Stop):
        trainer.run_mission()
    assert trainer.update.counts["applied"] == 1, trainer.update.counts
    return trainer.update.last_value, trainer.update.last_gradient


@pytest.mark.slow
def test_the_window_gradient_matches_central_differences_of_the_closed_loop():
    theta_h, c0, eps = 1.5, 10.0, 1e-4
    value, grad = _first_window(theta_h, c0)
    g_theta = float(grad["theta_h"].sum())  # the tied coordinate: every scenario and obstacle
    g_c = float(grad["terminal_cost.distance_weights"][0])
    fd_theta = (_first_window(theta_h + eps, c0)[0] - _first_window(theta_h - eps, c0)[0]) / (2 * eps)
    fd_c = (_first_window(theta_h, c0 + eps)[0] - _first_window(theta_h, c0 - eps)[0]) / (2 * eps)
    assert math.isfinite(value)
    assert g_c != 0.0 and abs(g_c - fd_c) <= 1e-3 * max(1.0, abs(fd_c)), (g_c, fd_c)
    assert abs(g_theta - fd_theta) <= 1e-3 * max(1.0, abs(fd_theta)), (g_theta, fd_theta)


@pytest.mark.slow
def test_the_observer_path_is_what_the_gradient_holds_fixed():
    """With the current observer the window's actions also depend on theta through the
    estimate (the past states it was fitted on), which the gradient holds fixed: the
    derivative then differs from the closed loop's by that path, and without the observer it
    does not (the test above)."""
    theta_h, c0, eps = 1.5, 10.0, 1e-4

    def window(c: float) -> tuple[float, dict[str, torch.Tensor]]:
        trainer = _trainer(theta_h, c, observer="current")
        trainer.update.__class__ = _OneWindow
        with pytest.raises(_Stop):
            trainer.run_mission()
        return trainer.update.last_value, trainer.update.last_gradient

    g_c = float(window(c0)[1]["terminal_cost.distance_weights"][0])
    fd_c = (window(c0 + eps)[0] - window(c0 - eps)[0]) / (2 * eps)
    assert g_c * fd_c > 0  # the same direction ...
    assert abs(g_c - fd_c) > 1e-3 * abs(fd_c)  # ... not the same number


def _transitions(critic: StateCritic, target: torch.Tensor, slope: float, per_step: float, episodes: int = 3):
    """Episodes straight at the target at 0.5 m a step, each step costing ``per_step``."""
    for e in range(episodes):
        x = 10.0 + 2.0 * e
        while x > 0.25:
            s = torch.tensor([x, 0.0, math.pi, 1.0, 0.0, 0.0], dtype=DT)
            s_next = s.clone()
            s_next[0] = x - 0.5
            critic.add(s, target, per_step, s_next, terminal=s_next[0] <= 0.25, truncated=False)
            x -= 0.5


@pytest.mark.parametrize("trace_decay", [0.0, 0.9, 1.0])
def test_the_critic_learns_the_cost_to_go_by_td(trace_decay):
    """A cost of 20 per 0.5 m step is V(s) = 40 per metre left (plus the step's offset): LSTD
    with any lambda finds the slope from the TD errors; its TD errors then vanish."""
    target = torch.zeros(2, dtype=DT)
    critic = StateCritic(["distance"], trace_decay=trace_decay, ridge=0.0)
    _transitions(critic, target, 40.0, 20.0)
    w = critic.fit()
    assert abs(float(w[1]) - 40.0) < 1e-6 * 40
    assert float(critic.td_errors().abs().max()) < 1e-4 * 20.0  # the distance's smoothing leaves ~1e-5
    # the gradient the actor sees: dV/ds = 40 per metre, pointing away from the target
    s = torch.tensor([3.0, 4.0, 0.0, 0.0, 0.0, 0.0], dtype=DT, requires_grad=True)
    g = torch.autograd.grad(critic(s, target), s)[0]
    assert torch.allclose(g[:2], torch.tensor([0.6, 0.8], dtype=DT) * 40.0, atol=1e-3)


def test_the_critic_checkpoints_and_keeps_a_bounded_buffer():
    target = torch.zeros(2, dtype=DT)
    critic = StateCritic(["distance", "closing_speed"], buffer_size=10)
    _transitions(critic, target, 40.0, 20.0, episodes=1)
    assert len(critic) == 10
    critic.fit()
    other = StateCritic(["distance", "closing_speed"], buffer_size=10)
    other.load_state_dict(critic.state_dict())
    assert torch.equal(other.weights, critic.weights) and torch.equal(other.td_errors(), critic.td_errors())
    with pytest.raises(ValueError, match="features"):
        StateCritic(["speed"])
    with pytest.raises(ValueError, match="trace_decay"):
        StateCritic(trace_decay=1.5)


def _learner(coordinates, **kwargs):
    theta_h = torch.nn.Parameter(torch.full((3, 2), 2.0, dtype=DT))
    weights = torch.nn.Parameter(torch.tensor([10.0, 1.0, 1.0], dtype=DT))
    opt = torch.optim.SGD([theta_h, weights], lr=0.1)
    return PathwiseUpdate(opt, {"theta_h": theta_h, "w": weights}, coordinates, **kwargs), theta_h, weights


def test_tied_coordinates_take_the_summed_gradient_and_stay_tied():
    up, theta_h, w = _learner({"theta_h": [[1.0, 1.0]], "w": [1.0, 0.0, 0.0]})
    target = torch.zeros(2, dtype=DT)
    # J = sum_ij k_ij theta_ij + 3 w_0 + 5 w_1: per obstacle the scenarios' sum, w_1 left out
    k = torch.tensor([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]], dtype=DT)
    res = up((k * theta_h).sum() + 3 * w[0] + 5 * w[1], torch.zeros(6, dtype=DT), target, terminal=True)
    assert res.applied
    assert torch.allclose(theta_h.detach(), 2.0 - 0.1 * torch.tensor([[9.0, 12.0]] * 3, dtype=DT))
    assert torch.allclose(w.detach(), torch.tensor([10.0 - 0.3, 1.0, 1.0], dtype=DT))


def test_guards_leave_theta_alone():
    up, theta_h, w = _learner({"theta_h": 1.0})
    target = torch.zeros(2, dtype=DT)
    before = theta_h.detach().clone()
    assert up(theta_h.sum(), torch.zeros(6, dtype=DT), target, terminal=True, ok=False).skipped == "solve_failed"
    assert up(torch.tensor(1.0, dtype=DT), torch.zeros(6, dtype=DT), target, terminal=True).skipped == "no_gradient"
    assert up(theta_h.sum() * math.inf, torch.zeros(6, dtype=DT), target, terminal=True).skipped == "nonfinite_grad"
    assert torch.equal(theta_h.detach(), before) and up.counts["applied"] == 0
    with pytest.raises(ValueError, match="coordinates\\['nope'\\]"):
        _learner({"nope": 1.0})
    with pytest.raises(ValueError, match="at least one"):
        _learner({"theta_h": 0.0})


@pytest.mark.slow
def test_a_pathwise_run_moves_theta_down_and_resumes_bit_identically(tmp_path, monkeypatch):
    """torchship-train's default learner, quick-sized (horizon 8, 12 s missions, windows of 8
    steps): theta^h falls from the conservative 3 (the closed loop is cheaper with less
    tightening), the step records carry the critic's TD errors, and a crash in mission 2 with
    the resume gives the uninterrupted run's every number (the critic's buffer is in the
    checkpoint)."""
    from test_trainer import resume_after_crash_matches

    from trainers.run import run_experiment
    from trainers.run_folder import RunFolder

    cfg = validate_config({
        "missions": 2, "mission": {"time_limit": 12.0}, "mpc": {"horizon": 8},
        "trainer": {"pathwise": {"window": 8}}, "evaluation": {"missions": 1, "workers": 1},
    })
    ref = run_experiment(cfg, tmp_path / "ref", progress=False, figures=False)
    assert ref["solves"]["q"] == 0 and ref["updates"]["applied"] >= 4
    # one theta^h per obstacle, shared by the scenarios: obstacle 1's falls; obstacle 2 is not
    # within the horizon of these 12 s missions, so nothing depends on its theta^h and it stays
    assert all(row[0] < 2.5 and row[1] == 3.0 for row in ref["theta_h_final"])
    ckpt = RunFolder(tmp_path / "ref").load_checkpoint(RunFolder(tmp_path / "ref").checkpoint_path(1))
    assert len(ckpt["update"]["critic"]["rows"]) > 10
    resume_after_crash_matches(cfg, tmp_path / "ref", tmp_path / "crashed", monkeypatch, step=3)


def test_a_non_finite_plant_jacobian_skips_its_window_and_the_run_goes_on(monkeypatch):
    """NaN * 0 is NaN: a NaN Jacobian attached to the state would poison the next solve's state.
    The chain is cut there instead, and the window's step is skipped for it."""
    from torchship.environment import ShipEnv

    real, calls = ShipEnv.transition_jacobians, [0]

    def nan_once(self, *args, **kwargs):
        calls[0] += 1
        F_s, F_a = real(self, *args, **kwargs)
        return (F_s * math.nan, F_a) if calls[0] == 3 else (F_s, F_a)

    monkeypatch.setattr(ShipEnv, "transition_jacobians", nan_once)
    trainer, _ = build_trainer(validate_config({
        "missions": 1, "mission": {"time_limit": 8.0}, "mpc": {"horizon": 6},
        "trainer": {"pathwise": {"window": 4}}, "evaluation": {"missions": 0},
    }))
    rec = trainer.run_mission()
    assert trainer.update.counts["nonfinite_jacobian"] == 1 and trainer.update.counts["applied"] >= 2
    assert rec.solve_failures == 0 and all(math.isfinite(s.cost) for s in rec.steps)
    assert all(bool(torch.isfinite(p).all()) for p in trainer.mpc.theta.parameters())
