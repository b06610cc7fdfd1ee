"""Tests of torchship.environment and torchship.plotting (float64 throughout)."""

from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest
import torch

from torchship.environment import (
    CurrentField,
    Ellipse,
    GaussMarkovWind,
    Mission,
    ShipEnv,
    StageCost,
    stage_cost,
)
from torchship.vessel import CyberShip2

DT = torch.float64


def t(x) -> torch.Tensor:
    return torch.as_tensor(x, dtype=DT)


@pytest.fixture(scope="module")
def paper() -> Mission:
    return Mission.paper(seed=0)


def calm_mission(**changes) -> Mission:
    """No current, no wind: a deterministic plant for hand-made scenarios."""
    fields = dict(
        start=t([0.0, 0.0, 0.0, 0.0, 0.0, 0.0]),
        target=t([30.0, 0.0]),
        current=CurrentField.zero(),
        wind=GaussMarkovWind.calm(),
    )
    fields.update(changes)
    return Mission(**fields)


def fixed_actions(n: int, seed: int = 7) -> list[np.ndarray]:
    g = np.random.default_rng(seed)
    lo, hi = np.array([-2.0, 0.0, 0.0]), np.array([2.0, 8.0, 8.0])
    return [lo + (hi - lo) * g.random(3) for _ in range(n)]


# ---------------------------------------------------------------------- gymnasium API
def test_check_env_passes_with_only_the_unavoidable_warnings(paper: Mission) -> None:
    from gymnasium.utils.env_checker import check_env

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        # no render modes: the render check would only warn that there is no registered spec
        check_env(ShipEnv(paper), skip_render_check=True)
    # The thrust box [-2, 2] x [0, 8]^2 cannot be "normalised" and the state is unbounded:
    # the spec asks for exactly these spaces, so these three warnings are expected.
    allowed = ("symmetric and normalized", "minimum value is -infinity", "maximum value is infinity")
    unexpected = [str(w.message) for w in caught if not any(a in str(w.message) for a in allowed)]
    assert unexpected == []


def test_spaces_are_float64_thrust_and_state(paper: Mission) -> None:
    env = ShipEnv(paper)
    assert env.action_space.dtype == np.float64 and env.observation_space.dtype == np.float64
    np.testing.assert_array_equal(env.action_space.low, [-2.0, 0.0, 0.0])
    np.testing.assert_array_equal(env.action_space.high, [2.0, 8.0, 8.0])
    assert env.observation_space.shape == (6,)


# ---------------------------------------------------------------------- determinism
def _rollout(mission: Mission, seed: int | None, actions: list[np.ndarray]) -> np.ndarray:
    env = ShipEnv(mission)
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for a in actions:
        obs, *_ = env.step(a)
        out.append(obs)
    return np.stack(out)


def test_same_seed_same_bits_different_seed_different(paper: Mission) -> None:
    actions = fixed_actions(6)
    a = _rollout(paper, 11, actions)
    b = _rollout(paper, 11, actions)
    c = _rollout(paper, 12, actions)
    assert np.array_equal(a, b)  # bit-identical, not merely close
    assert not np.allclose(a[1:], c[1:], rtol=0, atol=1e-12)  # the wind differs


def test_reset_without_seed_uses_the_mission_seed(paper: Mission) -> None:
    actions = fixed_actions(3)
    assert np.array_equal(_rollout(paper, None, actions), _rollout(paper, paper.seed, actions))


def test_checkpoint_resume_is_bit_identical(paper: Mission) -> None:
    actions = fixed_actions(6)
    env = ShipEnv(paper)
    env.reset(seed=3)
    for a in actions[:3]:
        env.step(a)
    snapshot = env.get_state()
    tail = [env.step(a)[0] for a in actions[3:]]
    other = ShipEnv(Mission.from_json(paper.to_json()))
    other.reset(seed=99)  # a different history, overwritten by the snapshot
    other.set_state(snapshot)
    assert other.t == pytest.approx(1.5)
    resumed = [other.step(a)[0] for a in actions[3:]]
    assert all(np.array_equal(x, y) for x, y in zip(tail, resumed))


# ---------------------------------------------------------------------- obstacles
def test_h_sign_inside_outside_boundary() -> None:
    e = Ellipse([2.0, -1.0], [3.0, 1.5], vessel_radius=0.5)
    a = e.inflated_radii
    assert float(e.h(t([2.0, -1.0]))) == pytest.approx(1.0)
    assert float(e.h(t([2.0 + 0.9 * a[0], -1.0]))) > 0  # inside
    assert float(e.h(t([2.0, -1.0 + 1.1 * a[1]]))) < 0  # outside
    th = torch.linspace(0, 2 * math.pi, 37, dtype=DT)
    boundary = e.center + torch.stack((a[0] * torch.cos(th), a[1] * torch.sin(th)), -1)
    assert torch.allclose(e.h(boundary), torch.zeros(37, dtype=DT), atol=1e-14)


def test_h_gradient_is_the_closed_form_and_batches() -> None:
    e = Ellipse([1.0, 4.0], [2.0, 0.7], vessel_radius=0.65)
    p = (torch.randn(5, 4, 2, dtype=DT, generator=torch.Generator().manual_seed(0)) * 3).requires_grad_()
    h = e.h(p)
    (grad,) = torch.autograd.grad(h.sum(), p)
    a = e.inflated_radii
    assert h.shape == (5, 4) and grad.shape == (5, 4, 2)
    assert torch.allclose(grad, -2.0 * (p.detach() - e.center) / (a * a), rtol=1e-14, atol=1e-14)  # module docstring
    assert torch.equal(h[2, 3], e.h(p[2, 3]))


def test_linearised_h_is_an_inner_approximation() -> None:
    e = Ellipse([0.0, 0.0], [2.0, 1.0], vessel_radius=0.3)
    g = torch.Generator().manual_seed(1)
    pbar, p = torch.randn(200, 2, dtype=DT, generator=g) * 3, torch.randn(200, 2, dtype=DT, generator=g) * 3
    pbar.requires_grad_()
    hbar = e.h(pbar)
    (grad,) = torch.autograd.grad(hbar.sum(), pbar)
    hbar, pbar = hbar.detach(), pbar.detach()
    lin = hbar + (grad * (p - pbar)).sum(-1)
    assert bool((lin >= e.h(p) - 1e-12).all())  # concave: the tangent plane lies above


def _brute_force_distance(e: Ellipse, p: torch.Tensor) -> torch.Tensor:
    """Dense sampling of the boundary, refined by zooming in on the best angle."""
    (cx, cy), (rx, ry) = e.center.tolist(), e.radii.tolist()

    def dist(theta: torch.Tensor) -> torch.Tensor:
        b = torch.stack((cx + rx * torch.cos(theta), cy + ry * torch.sin(theta)), -1)
        return torch.linalg.vector_norm(b - p.unsqueeze(1), dim=-1)

    n = 20001
    theta = torch.linspace(0, 2 * math.pi, n, dtype=DT).expand(p.shape[0], n)
    width = 2 * math.pi / (n - 1)
    for _ in range(6):
        d = dist(theta)
        best = theta.gather(1, d.argmin(1, keepdim=True))
        theta = best + torch.linspace(-width, width, 201, dtype=DT)
        width /= 50
    unsigned = dist(theta).min(1).values
    z = (p - e.center) / e.radii
    return torch.where((z * z).sum(-1) < 1, -unsigned, unsigned) - e.vessel_radius


@pytest.mark.parametrize("radii", [(3.0, 1.0), (1.0, 3.0), (2.0, 2.0), (5.0, 0.3)])
def test_distance_matches_brute_force(radii: tuple[float, float]) -> None:
    e = Ellipse([1.0, 2.0], radii, vessel_radius=0.65)
    g = torch.Generator().manual_seed(2)
    rand = e.center + torch.randn(300, 2, dtype=DT, generator=g) * 4
    special = e.center + t([[0.0, 0.0], [0.0, 0.5], [0.5, 0.0], [radii[0], 0.0], [0.0, radii[1]],
                            [0.1, 0.0], [0.0, -0.1], [radii[0] + 2, 0.0], [0.0, -radii[1] - 2]])
    p = torch.cat((rand, special))
    assert torch.allclose(e.distance(p), _brute_force_distance(e, p), rtol=0, atol=1e-9)


def test_distance_batched_and_closest_point_on_boundary() -> None:
    e = Ellipse([0.0, 0.0], [2.0, 1.0])
    p = torch.randn(3, 7, 2, dtype=DT, generator=torch.Generator().manual_seed(3)) * 3
    assert e.distance(p).shape == (3, 7)
    x = e.closest_point(p)
    assert torch.allclose(((x / e.radii) ** 2).sum(-1), torch.ones(3, 7, dtype=DT), atol=1e-13)


def test_ellipse_dict_round_trip_and_validation() -> None:
    e = Ellipse([1.0, 2.0], [0.1 + 0.2, 3.0], 0.65)
    assert Ellipse.from_dict(json.loads(json.dumps(e.to_dict()))) == e
    with pytest.raises(ValueError, match="radii"):
        Ellipse([0.0, 0.0], [1.0, 0.0])
    with pytest.raises(ValueError, match="radii"):
        Ellipse([0.0, 0.0], [1.0, float("nan")])
    with pytest.raises(ValueError, match="center"):
        Ellipse([0.0, 0.0, 0.0], [1.0, 1.0])
    with pytest.raises(ValueError, match="vessel_radius"):
        Ellipse([0.0, 0.0], [1.0, 1.0], vessel_radius=-0.1)
    with pytest.raises(ValueError, match="position"):
        e.h(torch.zeros(4, 3, dtype=DT))
    with pytest.raises(ValueError, match="position"):
        e.distance(t([float("nan"), 0.0]))


# ---------------------------------------------------------------------- current
@pytest.fixture(scope="module")
def field() -> CurrentField:
    return CurrentField([3.0, -2.0], [[10.0, 5.0], [20.0, -3.0]], [8.0, 6.0])


def test_current_is_the_autograd_gradient_of_the_rbf_sum(field: CurrentField) -> None:
    p = (torch.randn(50, 2, dtype=DT, generator=torch.Generator().manual_seed(4)) * 10 + 12).requires_grad_()
    (grad,) = torch.autograd.grad(field.potential(p).sum(), p)
    assert torch.allclose(field.velocity(p), grad, rtol=1e-13, atol=1e-16)
    v, jac = field.velocity_and_jacobian(p.detach())
    assert torch.allclose(v, grad, rtol=1e-13, atol=1e-16)
    jac_ref = torch.func.vmap(torch.func.jacrev(field.velocity))(p.detach())
    assert torch.allclose(jac, jac_ref, rtol=1e-12, atol=1e-16)
    assert torch.allclose(jac, jac.transpose(-1, -2), atol=1e-16)  # a Hessian


def test_current_field_drives_the_plant_under_torch_func(field: CurrentField) -> None:
    # the vessel differentiates the plant with vmap(jacrev(step)) when a field is given
    vessel = CyberShip2()
    s, a = t([[8.0, 4.0, 0.3, 0.8, 0.1, 0.05]]), t([[0.5, 5.0, 6.0]])
    _, A, B = vessel.step_jacobian(s, a, 0.5, current=field, substeps=2)
    A_ref = torch.autograd.functional.jacobian(lambda x: vessel.step(x, a, 0.5, current=field, substeps=2), s)
    assert torch.allclose(A, A_ref.reshape(1, 6, 6), rtol=1e-10, atol=1e-12)
    assert B.shape == (1, 6, 3)


def test_random_current_peak_speed_and_seeding() -> None:
    f = CurrentField.random(5, region=((0.0, 40.0), (-10.0, 20.0)), n=2, speed=(0.1, 0.25), width=(6.0, 15.0))
    q, b, rho = f.strengths, f.centers, f.widths
    peak = q.abs() / rho * math.exp(-0.5)
    assert bool(((peak >= 0.1) & (peak <= 0.25)).all())
    assert bool(((rho >= 6) & (rho <= 15)).all())
    assert bool(((b[:, 0] >= 0) & (b[:, 0] <= 40) & (b[:, 1] >= -10) & (b[:, 1] <= 20)).all())
    one = CurrentField(q[:1], b[:1], rho[:1])  # a single RBF peaks at distance rho
    at_rho = b[0] + rho[0] * t([0.6, 0.8])
    assert float(torch.linalg.vector_norm(one.velocity(at_rho))) == pytest.approx(float(peak[0]), rel=1e-13)
    assert CurrentField.random(5) == CurrentField.random(5)
    assert CurrentField.random(5) != CurrentField.random(6)
    g = torch.Generator().manual_seed(5)
    assert CurrentField.random(g) != CurrentField.random(g)  # the generator is advanced


def test_current_dict_round_trip_zero_and_validation(field: CurrentField) -> None:
    assert CurrentField.from_dict(json.loads(json.dumps(field.to_dict()))) == field
    z = CurrentField.from_dict(json.loads(json.dumps(CurrentField.zero().to_dict())))
    v, jac = z.velocity_and_jacobian(torch.ones(4, 2, dtype=DT))
    assert torch.equal(v, torch.zeros(4, 2, dtype=DT)) and torch.equal(jac, torch.zeros(4, 2, 2, dtype=DT))
    with pytest.raises(ValueError, match="centers"):
        CurrentField([1.0, 2.0], [[0.0, 0.0]], [1.0, 1.0])
    with pytest.raises(ValueError, match="widths"):
        CurrentField([1.0], [[0.0, 0.0]], [0.0])
    with pytest.raises(ValueError, match="strengths"):
        CurrentField([float("nan")], [[0.0, 0.0]], [1.0])
    with pytest.raises(ValueError, match="position"):
        field.velocity(torch.zeros(3, dtype=DT))


# ---------------------------------------------------------------------- wind
def test_wind_bounded_reproducible_and_resumable() -> None:
    w = GaussMarkovWind(time_constant=2.0, sigma=(0.5, 0.5, 0.1), bound=(0.6, 0.4, 0.1), seed=1)
    xs = torch.stack([w.sample(0.5) for _ in range(1500)])
    assert bool((xs.abs() <= t([0.6, 0.4, 0.1])).all())
    assert bool((xs.abs().amax(0) == t([0.6, 0.4, 0.1])).all())  # the clip is actually active
    w2 = GaussMarkovWind(time_constant=2.0, sigma=(0.5, 0.5, 0.1), bound=(0.6, 0.4, 0.1), seed=1)
    assert torch.equal(torch.stack([w2.sample(0.5) for _ in range(1500)]), xs)
    w2.reset(1)  # re-seeding replays the sequence; another seed gives another one
    assert torch.equal(torch.stack([w2.sample(0.5) for _ in range(5)]), xs[:5])
    w2.reset(2)
    assert not torch.equal(torch.stack([w2.sample(0.5) for _ in range(5)]), xs[:5])
    state = w.state_dict()
    ahead = torch.stack([w.sample(0.5) for _ in range(20)])
    w3 = GaussMarkovWind.from_dict(w.to_dict())
    w3.load_state_dict(state)
    assert torch.equal(torch.stack([w3.sample(0.5) for _ in range(20)]), ahead)


def test_wind_exact_discretisation_and_stationary_spread() -> None:
    w = GaussMarkovWind(time_constant=4.0, sigma=(0.0, 0.0, 0.0), bound=(1.0, 1.0, 1.0))
    w.load_state_dict({"generator": w.state_dict()["generator"], "value": t([0.5, -0.5, 0.05])})
    assert torch.equal(w.sample(1.5), math.exp(-1.5 / 4.0) * t([0.5, -0.5, 0.05]))
    wide = GaussMarkovWind(time_constant=1.0, sigma=(0.3, 0.3, 0.05), bound=(100.0, 100.0, 100.0), seed=4)
    xs = torch.stack([wide.sample(3.0) for _ in range(4000)])  # nearly independent draws
    assert torch.allclose(xs.std(0), t([0.3, 0.3, 0.05]), rtol=0.06)


def test_wind_validation() -> None:
    with pytest.raises(ValueError, match="time_constant"):
        GaussMarkovWind(time_constant=0.0)
    with pytest.raises(ValueError, match="sigma"):
        GaussMarkovWind(sigma=(0.3, -0.1, 0.05))
    with pytest.raises(ValueError, match="bound"):
        GaussMarkovWind(bound=(0.3, 0.1))
    with pytest.raises(ValueError, match="seed"):
        GaussMarkovWind(seed=-1)
    with pytest.raises(ValueError, match="dt"):
        GaussMarkovWind().sample(float("nan"))


# ---------------------------------------------------------------------- cost
def test_cost_parts_add_up_exactly_batched(paper: Mission) -> None:
    g = torch.Generator().manual_seed(6)
    s = torch.randn(4, 5, 6, dtype=DT, generator=g) * t([10, 5, 1, 1, 0.3, 0.3]) + t([15, 4, 0, 0, 0, 0])
    a = torch.rand(5, 3, dtype=DT, generator=g) * t([4, 8, 8]) - t([2, 0, 0])
    c = stage_cost(s, a, paper)
    assert isinstance(c, StageCost) and c.total.shape == (4, 5)
    assert torch.equal(c.total, c.power + c.time + c.obstacle)
    assert bool((c.obstacle > 0).any()) and bool((c.obstacle == 0).any())


def test_cost_matches_a_hand_computation() -> None:
    obstacle = Ellipse([10.0, 0.0], [2.0, 1.0])  # takes the mission's vessel radius 0.5
    m = calm_mission(obstacles=[obstacle], obstacle_weights=[150.0], vessel_radius=0.5,
                     time_penalty=7.0, danger_distance=0.25)
    s = t([8.0, 0.6, 0.2, 0.9, -0.1, 0.05])
    a = t([1.0, 3.0, 5.0])
    # tau = [f2 + f3, f1, 0.5 f1 - 0.1 f2 + 0.1 f3] = [8, 1, 0.7]
    power = abs(8.0 * 0.9) + abs(1.0 * -0.1) + abs(0.7 * 0.05)
    h = 1 - ((8.0 - 10.0) / 2.5) ** 2 - (0.6 / 1.5) ** 2  # = 0.2
    obstacle_cost = 150.0 * max(0.0, h + 0.25)
    c = stage_cost(s, a, m)
    assert float(c.power) == pytest.approx(power, rel=1e-14)
    assert float(c.time) == 7.0
    assert float(c.obstacle) == pytest.approx(obstacle_cost, rel=1e-13)
    assert float(c.total) == pytest.approx(power + 7.0 + obstacle_cost, rel=1e-14)


# ---------------------------------------------------------------------- mission
def test_mission_dict_and_json_round_trip_exactly(paper: Mission) -> None:
    for m in (paper, Mission.random(3), calm_mission()):
        back = Mission.from_json(m.to_json())
        assert back == m and back.to_json() == m.to_json()
        assert torch.equal(back.current.strengths, m.current.strengths)
        assert torch.equal(back.start, m.start) and torch.equal(back.obstacle_weights, m.obstacle_weights)
        assert Mission.from_dict(m.to_dict()) == m


def test_paper_mission_geometry_and_seeds(paper: Mission) -> None:
    assert float(torch.linalg.vector_norm(paper.target - paper.start[:2])) > 30.0
    assert torch.equal(paper.start[3:], torch.zeros(3, dtype=DT))  # at rest
    heading = t([math.cos(float(paper.start[2])), math.sin(float(paper.start[2]))])
    to_target = (paper.target - paper.start[:2]) / torch.linalg.vector_norm(paper.target - paper.start[:2])
    assert torch.allclose(heading, to_target, atol=1e-15)  # heading at the target
    line = paper.start[:2] + torch.linspace(0, 1, 400, dtype=DT)[:, None] * (paper.target - paper.start[:2])
    worst = paper.h(line).amax(0)  # per obstacle
    assert len(paper.obstacles) == 2
    assert bool((worst + paper.danger_distance > 0).all())  # the straight route enters both danger zones
    assert float(worst.max()) > 0  # and goes through one obstacle
    assert Mission.paper(1).current != paper.current and Mission.paper(0).current == paper.current
    assert Mission.paper(1).obstacles == paper.obstacles and torch.equal(Mission.paper(1).target, paper.target)


def test_random_mission_keeps_start_and_target_clear() -> None:
    for seed in range(5):
        m = Mission.random(seed, clearance=2.0)
        assert Mission.random(seed) == m
        for p in (m.start[:2], m.target):
            assert bool((m.clearance(p) >= 2.0).all())
        assert 35.0 <= float(torch.linalg.vector_norm(m.target)) <= 45.0
    assert Mission.random(0) != Mission.random(1)


@pytest.mark.parametrize(
    "change, name",
    [
        (dict(dt=0.0), "dt"),
        (dict(substeps=0), "substeps"),
        (dict(substeps=2.5), "substeps"),
        (dict(time_limit=0.1), "time_limit"),
        (dict(target_radius=-1.0), "target_radius"),
        (dict(vessel_radius=-0.1), "vessel_radius"),
        (dict(seed=-1), "seed"),
        (dict(time_penalty=float("nan")), "time_penalty"),
        (dict(danger_distance=-0.3), "danger_distance"),
        (dict(obstacle_weights=[1.0]), "obstacle_weights"),
        (dict(obstacle_weights=[1.0, -1.0]), "obstacle_weights"),
        (dict(start=[0.0, 0.0, 0.0]), "start"),
        (dict(target=[1.0, float("nan")]), "target"),
        (dict(start=[13.0, 4.5, 0.0, 0.0, 0.0, 0.0]), "start"),  # inside obstacle 1
        (dict(obstacles=[Ellipse([13.0, 4.5], [1.0, 1.0], 0.3), Ellipse([30.0, 0.0], [1.0, 1.0])]), "vessel_radius"),
        (dict(current=[0.1, 0.0]), "current"),
    ],
)
def test_bad_mission_fields_raise_naming_the_field(paper: Mission, change: dict, name: str) -> None:
    with pytest.raises(ValueError, match=name):
        paper.replace(**change)


# ---------------------------------------------------------------------- env behaviour
def test_step_reward_info_and_plant(paper: Mission) -> None:
    env = ShipEnv(paper)
    obs, info = env.reset(seed=5)
    assert np.array_equal(obs, paper.start.numpy())
    wind = info["tau_wind"]
    a = np.array([0.5, 6.0, 7.0])
    obs2, reward, terminated, truncated, info = env.step(a)
    expected_cost = stage_cost(paper.start, t(a), paper)
    assert reward == -float(expected_cost.total)
    assert info["cost"] == expected_cost.as_floats()
    assert np.array_equal(info["tau_wind"], wind)  # the wind held over the step
    expected = env.vessel.step(paper.start, t(a), paper.dt, current=paper.current, tau_wind=t(wind),
                               substeps=paper.substeps)
    # the env integrates with the compiled kernel: torch's RK4 to rounding
    np.testing.assert_allclose(obs2, expected.numpy(), rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(info["current"], paper.current.velocity(expected[:2]).numpy(), rtol=1e-12, atol=1e-15)
    assert info["time"] == env.t == 0.5 and not terminated and not truncated
    assert info["clearance"] == pytest.approx(float(paper.clearance(expected[:2]).min()))
    assert np.array_equal(env.state.numpy(), obs2)


def test_terminates_at_target_and_truncates_at_time_limit() -> None:
    m = calm_mission(start=t([0.0, 0.0, 0.0, 1.2, 0.0, 0.0]), target=t([2.0, 0.0]), target_radius=1.0)
    env = ShipEnv(m)
    env.reset()
    _, _, terminated, truncated, _ = env.step([0.0, 8.0, 8.0])  # ~1.4 m from the target
    steps = 1
    while not terminated:
        _, _, terminated, truncated, _ = env.step([0.0, 8.0, 8.0])
        steps += 1
    assert float(torch.linalg.vector_norm(env.state[:2] - m.target)) < 1.0 and steps == 2 and not truncated
    with pytest.raises(RuntimeError, match="reset"):
        env.step([0.0, 0.0, 0.0])
    env = ShipEnv(calm_mission(time_limit=2.0))
    env.reset()
    flags = [env.step([0.0, 0.0, 0.0])[3] for _ in range(4)]
    assert flags == [False, False, False, True] and env.t == 2.0


def test_collision_flag_and_clearance() -> None:
    m = calm_mission(obstacles=[Ellipse([5.0, 0.0], [1.0, 1.0])], start=t([2.0, 0.0, 0.0, 1.2, 0.0, 0.0]))
    env = ShipEnv(m)
    _, info = env.reset()
    assert not info["collision"] and info["clearance"] == pytest.approx(5.0 - 2.0 - 1.0 - 0.65)
    hits = []
    for _ in range(4):
        _, _, _, _, info = env.step([0.0, 8.0, 8.0])
        hits.append(info["collision"])
    assert hits[-1] and not hits[0] and info["clearance"] < 0


def test_actions_are_checked_not_clipped(paper: Mission) -> None:
    env = ShipEnv(paper)
    env.reset()
    with pytest.raises(ValueError, match=r"action .*a_max = \[2.0, 8.0, 8.0\]"):
        env.step([0.0, 8.0 + 1e-6, 0.0])
    with pytest.raises(ValueError, match="action"):
        env.step([-2.1, 0.0, 0.0])
    with pytest.raises(ValueError, match="action"):
        env.step([0.0, float("nan"), 0.0])
    with pytest.raises(ValueError, match="action"):
        env.step([0.0, 1.0])
    with pytest.raises(ValueError, match="action"):
        env.step(np.zeros((1, 3)))
    assert torch.equal(env.check_action([2.0 + 5e-10, 8.0, -5e-10]), t([2.0, 8.0, 0.0]))  # rounding clips
    with pytest.raises(ValueError, match="seed"):
        env.reset(seed=-3)
    with pytest.raises(RuntimeError, match="reset"):
        ShipEnv(paper).step([0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="mission"):
        ShipEnv(paper.to_dict())  # type: ignore[arg-type]


def test_reset_option_start_and_bad_options(paper: Mission) -> None:
    env = ShipEnv(paper)
    s0 = np.array([1.0, -1.0, 0.1, 0.5, 0.0, 0.0])
    obs, _ = env.reset(options={"start": s0})
    assert np.array_equal(obs, s0)
    with pytest.raises(ValueError, match="options"):
        env.reset(options={"begin": s0})
    with pytest.raises(ValueError, match="start"):
        env.reset(options={"start": s0[:5]})


# ---------------------------------------------------------------------- plotting
def test_plot_mission_writes_png_without_pyplot(tmp_path, paper: Mission) -> None:
    from matplotlib._pylab_helpers import Gcf

    from torchship.plotting import plot_mission

    traj = torch.stack([paper.start[:2] + k / 10 * (paper.target - paper.start[:2]) for k in range(11)])
    path = tmp_path / "maps" / "mission.png"
    fig = plot_mission(paper, {"straight": traj, "other": traj.numpy() + 1.0}, path=path, title="test")
    assert path.stat().st_size > 10_000 and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    ax = fig.axes[0]
    assert ax.get_xlabel() == "East y [m]" and ax.get_ylabel() == "North x [m]"
    labels = ax.get_legend_handles_labels()[1]
    assert {"straight", "other", "start", "obstacle"} <= set(labels)
    line = next(l for l in ax.get_lines() if l.get_label() == "straight")
    assert np.allclose(line.get_xdata(), traj[:, 1].numpy())  # east is horizontal
    assert Gcf.get_num_fig_managers() == 0


def test_a_vessel_subclass_integrates_through_its_own_step(paper: Mission) -> None:
    """The compiled plant is CyberShip2's; a subclass (changed dynamics) is stepped by its own
    ``step``, whose result the env returns."""
    from torchship.vessel import CyberShip2

    class Pushed(CyberShip2):
        def step(self, state, thrust, dt, **kw):
            return super().step(state, thrust, dt, **kw) + torch.tensor([1.0, 0.0, 0.0, 0.0, 0.0, 0.0], dtype=torch.float64)

    a = np.array([0.5, 6.0, 7.0])
    plain, pushed = ShipEnv(paper), ShipEnv(paper, vessel=Pushed())
    plain.reset(seed=5)
    pushed.reset(seed=5)
    o1, o2 = plain.step(a)[0], pushed.step(a)[0]
    assert o2[0] - o1[0] == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(o2[1:], o1[1:], rtol=1e-13, atol=1e-13)
