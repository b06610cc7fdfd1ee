"""trainers: the Q-learning loop, the run folder (resume, determinism, figures) and the config."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

import torchship as ts
from torchship.mpc import SQPSettings
from torchship.rl import GaussianExploration, Learner
from trainers import cli
from trainers.build import build_missions, build_mpc, build_optimizer, build_trainer, mission_seeds
from trainers.config import Config, ConfigError, load_config, validate_config
from trainers.evaluation import evaluate
from trainers.run import run_experiment
from trainers.run_folder import RunFolder
from trainers.trainer import OBSERVERS, QLearningTrainer, Trainer, sync_terminal_controller

DT = torch.float64
# 6 m south-west of obstacle 1, heading north-east at 0.8 m/s: the tightened constraints are
# active from the first step, so theta^h learns within a few steps
NEAR_OBSTACLE = [4.0, 1.0, 0.3, 0.8, 0.0, 0.0]
# 2.5 m short of the target, heading at it: the MPC's prediction reaches it at once
NEAR_TARGET = [37.6, 9.4, 0.245, 0.5, 0.0, 0.0]
HORIZON = 6


def mission(seed: int = 0, start=NEAR_OBSTACLE, time_limit: float = 3.0) -> ts.Mission:
    return ts.Mission.paper(seed, start=torch.tensor(start, dtype=DT), time_limit=time_limit)


def make_trainer(missions, lr=3e-3, theta_h=1.0, learner=None, **kwargs) -> QLearningTrainer:
    """``learner(optimizer, mpc)``: the trainer's learner (default: the paper's Q-learning step)."""
    mpc = ts.ScenarioTreeMPC.paper(missions[0], horizon=HORIZON, sqp=SQPSettings(kkt_tol=1e-6, max_iter=50),
                                   theta_kwargs={"theta_h": theta_h})
    opt = torch.optim.SGD([mpc.theta.theta_h], lr=lr)
    ex = GaussianExploration(mpc.vessel.a_min, mpc.vessel.a_max, [0.1, 0.3, 0.3], seed=5)
    update = None if learner is None else learner(opt, mpc)
    return QLearningTrainer(mpc, missions, opt, ex, cost_scale=0.15, max_grad_norm=50.0, update=update, **kwargs)


class Crash(RuntimeError):
    """The crash :func:`crash_in_mission_2` raises."""


def crash_in_mission_2(monkeypatch, step: int) -> None:
    """Make a run raise :class:`Crash` at ``step`` of its second mission: an interruption
    mid-mission, after mission 1's checkpoint."""
    from trainers.callbacks import TensorBoardLogger

    log_step = TensorBoardLogger.on_step

    def crash(self, trainer, rec):
        log_step(self, trainer, rec)
        if trainer.next_mission == 1 and rec.step == step:
            raise Crash

    monkeypatch.setattr(TensorBoardLogger, "on_step", crash)


def resume_after_crash_matches(cfg: Config, ref: Path, out: Path, monkeypatch, step: int = 3) -> dict:
    """Run ``cfg`` into ``out``, crash it at ``step`` of mission 2, resume it, and assert that
    its summary, steps and missions are the uninterrupted run's in ``ref`` (but for timings);
    returns the resumed summary."""
    from trainers.run import run_experiment
    from trainers.run_folder import RunFolder

    crash_in_mission_2(monkeypatch, step)
    with pytest.raises(Crash):
        run_experiment(cfg, out, progress=False, figures=False)
    monkeypatch.undo()
    again = run_experiment(cfg, out, resume=True, progress=False, figures=False)
    a, b = RunFolder(ref), RunFolder(out)
    assert _no_wall_time(json.loads(b.summary.read_text())) == _no_wall_time(json.loads(a.summary.read_text()))
    assert _steps_without_timing(a) == _steps_without_timing(b)
    assert _missions_without_timing(a) == _missions_without_timing(b)
    return again


class Recorder:
    def __init__(self):
        self.steps, self.ends, self.starts = [], [], []

    def on_mission_start(self, trainer, index, mission):
        self.starts.append(index)

    def on_step(self, trainer, rec):
        self.steps.append(rec)

    def on_mission_end(self, trainer, rec):
        self.ends.append(rec)


# ---------------------------------------------------------------------- the loop
def test_short_mission_trains_end_to_end():
    cb = Recorder()
    trainer = make_trainer([mission()], callbacks=[cb])
    theta0 = trainer.mpc.theta.theta_h.detach().clone()
    (rec,) = trainer.train()
    m = trainer.missions[0]
    assert rec.num_steps == m.max_steps == 6 and rec.truncated and not rec.terminated
    assert cb.starts == [0] and cb.ends == [rec] and len(cb.steps) == rec.num_steps
    # two solves per learning step (Q(s, a) and V(s+), reused as the next V(s)) + the first V(s_0)
    assert rec.solves == {"value": rec.num_steps + 1, "q": rec.num_steps, "terminal": 0}
    assert [s.solves for s in rec.steps] == [3] + [2] * (rec.num_steps - 1)
    assert rec.updates["applied"] + rec.updates["solve_failed"] == rec.num_steps and rec.updates["applied"] >= 4
    # theta^h learned, stayed >= 0 (projection) and finite; the record's theta is the live one
    th = trainer.mpc.theta.theta_h.detach()
    assert not torch.equal(th, theta0) and bool((th >= 0).all() and th.isfinite().all())
    assert rec.theta_end["theta_h"] == th.tolist() == rec.steps[-1].theta_h
    # J is the sum of the stage costs, whose parts add up; the state log is the env's
    assert rec.cost == pytest.approx(sum(s.cost for s in rec.steps), rel=1e-14)
    for s in rec.steps:
        assert s.cost == pytest.approx(s.cost_power + s.cost_time + s.cost_obstacle, rel=1e-14)
        assert s.phase == "learn" and s.update_applied == (s.update_skipped == "")
        a, lo, hi = torch.tensor(s.action), trainer.mpc.vessel.a_min, trainer.mpc.vessel.a_max
        assert bool((a >= lo).all() and (a <= hi).all())
    assert any(s.action != s.policy_action for s in rec.steps)  # exploration acted
    arr = rec.arrays()
    M, N = trainer.mpc.tree.num_scenarios, HORIZON
    assert arr["states"].shape == (7, 6) and arr["predictions"].shape == (6, M, N + 1, 2)
    assert arr["states"][0].tolist() == NEAR_OBSTACLE
    assert 0 < rec.min_clearance < 6


class ConstantStep(Learner):
    """A fifth learner, one class: no Q solve; each transition steps theta by -lr * 1 and is kept."""

    needs_q_solve = False
    count_keys = ("applied", "nonfinite_theta")

    def __init__(self, optimizer, project=None):
        super().__init__(optimizer, project=project)
        self.seen = []

    def learn(self, transition):
        self.seen.append(transition)
        params = [p for p in self.params if p.requires_grad]
        return self._apply(params, [torch.ones_like(p) for p in params], transition.cost, 1.0, None)


def test_a_new_learner_is_one_class_the_loop_runs_by_its_declarations():
    assert QLearningTrainer is Trainer
    trainer = make_trainer([mission()], lr=1e-3, learner=lambda opt, mpc: ConstantStep(opt))
    theta0 = trainer.mpc.theta.theta_h.detach().clone()
    (rec,) = trainer.train()
    upd = trainer.update
    # needs_q_solve = False: no Q solve, one V solve per step (+ the first V(s_0))
    assert rec.solves == {"value": rec.num_steps + 1, "q": 0, "terminal": 0}
    assert len(upd.seen) == rec.num_steps and all(t.q is None for t in upd.seen)
    assert [t.cost for t in upd.seen] == [0.15 * s.cost for s in rec.steps]  # kappa L
    assert [bool(t.terminal) for t in upd.seen] == [False] * rec.num_steps and upd.seen[-1].end_episode
    for t, s in zip(upd.seen, rec.steps):
        assert t.exploration.tolist() == (torch.tensor(s.action, dtype=DT) - torch.tensor(s.policy_action, dtype=DT)).tolist()
    # every step applied through the shared tail and counted
    assert rec.updates == {"applied": rec.num_steps, "nonfinite_theta": 0} == upd.counts
    torch.testing.assert_close(trainer.mpc.theta.theta_h.detach(), theta0 - 1e-3 * rec.num_steps, rtol=0, atol=1e-15)
    # its checkpoint is the base's: the counters, validated on load
    fresh = ConstantStep(trainer.optimizer)
    fresh.load_state_dict(upd.state_dict())
    assert fresh.counts == upd.counts
    with pytest.raises(ValueError, match="counts must have the keys"):
        fresh.load_state_dict({"counts": {"applied": 1}})
    with pytest.raises(NotImplementedError, match="learns from steps"):
        fresh.perturb()


def test_the_trainer_refuses_what_is_no_learner():
    with pytest.raises(ValueError, match="must be a torchship.rl.Learner"):
        make_trainer([mission()], learner=lambda opt, mpc: object())


def test_learning_stops_when_the_prediction_reaches_the_target():
    trainer = make_trainer([mission(start=NEAR_TARGET, time_limit=20.0)])
    (rec,) = trainer.train()
    assert rec.learning_stop_step is not None and rec.terminated  # the terminal controller brought it in
    k = rec.learning_stop_step
    assert all(s.phase == "learn" for s in rec.steps[:k]) and all(s.phase == "terminal" for s in rec.steps[k:])
    after = rec.steps[k:]
    assert all(not s.update_applied and math.isnan(s.delta) for s in after)
    assert all(s.theta_h == rec.steps[k - 1].theta_h if k else True for s in after)
    assert all(s.action == s.policy_action for s in after)  # no exploration after learning
    # the hand-over solve + one per terminal step (none after the last)
    assert rec.solves["terminal"] == len(after)
    pred = np.asarray(rec.stop_prediction)
    assert np.linalg.norm(pred[0, -1] - trainer.missions[0].target.numpy()) < trainer.missions[0].target_radius


def test_three_solves_per_step_without_reuse():
    trainer = make_trainer([mission(time_limit=1.5)], reuse_value_solve=False)
    (rec,) = trainer.train()
    assert [s.solves for s in rec.steps] == [4, 3, 2]  # the last step needs no policy re-solve


def test_evaluation_learns_nothing_and_checks_missions():
    trainer = make_trainer([mission()])
    before = {k: v.clone() for k, v in trainer.mpc.theta.state_dict().items()}
    (ev,) = trainer.evaluate([mission(seed=4)])
    assert all(s.phase == "eval" and not s.update_applied for s in ev.steps)
    assert all(s.action == s.policy_action for s in ev.steps)
    assert sum(ev.solves.values()) == ev.num_steps  # one solve per step, the last step none + the first
    assert all(torch.equal(v, before[k]) for k, v in trainer.mpc.theta.state_dict().items())
    other = ts.Mission.paper(0, target=torch.tensor([30.0, 10.0], dtype=DT))
    with pytest.raises(ValueError, match="target"):
        trainer.evaluate([other])
    with pytest.raises(ValueError, match="target"):
        make_trainer([mission(), other])


@pytest.mark.parametrize("observer", ["current", "additive", None])
def test_terminal_controller_solves_with_the_observers_model(observer):
    """The terminal phase's solves get the observer's model state and disturbance, the observer
    having seen every transition of the mission, the learning phase's too (checked against an
    observer fed the same transitions)."""
    trainer = make_trainer([mission(start=NEAR_TARGET, time_limit=20.0)], observer=observer)
    calls = []
    solve = trainer.terminal.value

    def spy(state, warm_start="auto", disturbance=None):
        calls.append((state.clone(), None if disturbance is None else disturbance.clone()))
        return solve(state, warm_start, disturbance)

    trainer.terminal.value = spy
    (rec,) = trainer.train()
    k = rec.learning_stop_step
    assert k is not None and len(calls) >= 3
    states = [torch.tensor(r.state, dtype=DT) for r in rec.steps]
    actions = [torch.tensor(r.action, dtype=DT) for r in rec.steps]
    ref = None if observer is None else OBSERVERS[observer](trainer.mpc.vessel, trainer.mpc.dt, trainer.observer_gain)
    seen = 0
    for j, (st, d) in enumerate(calls):  # the hand-over solve at step k, then one per terminal step
        i = k + j
        if ref is None:
            assert d is None and torch.equal(st, states[i])
            continue
        for t in range(seen, i):
            ref.update(states[t], actions[t], states[t + 1])
        seen = i
        assert torch.equal(d, ref.disturbance) and torch.equal(st, ref.model_state(states[i]))
    if observer == "current":
        with pytest.raises(ValueError, match="observer must be one of"):
            make_trainer([mission()], observer="kalman")


def test_observe_in_learning_gives_v_and_q_the_same_model():
    """With ``observe_in_learning`` the learning MPC's V(s_t) and Q(s_t, a_t) both solve from the
    model state of s_t with the estimate of the transitions before t (Q must share V's model)."""
    trainer = make_trainer([mission(time_limit=2.0)], observer="current", observe_in_learning=True)
    calls = {"value": [], "q": []}
    value, q_value = trainer.mpc.value, trainer.mpc.q_value

    def spy_v(state, warm_start="auto", disturbance=None):
        calls["value"].append((state.clone(), disturbance.clone()))
        return value(state, warm_start, disturbance)

    def spy_q(state, action, warm_start="auto", disturbance=None):
        calls["q"].append((state.clone(), action.clone(), disturbance.clone()))
        return q_value(state, action, warm_start, disturbance)

    trainer.mpc.value, trainer.mpc.q_value = spy_v, spy_q
    (rec,) = trainer.train()
    states = [torch.tensor(r.state, dtype=DT) for r in rec.steps]
    actions = [torch.tensor(r.action, dtype=DT) for r in rec.steps]
    assert len(calls["q"]) == rec.num_steps and len(calls["value"]) >= rec.num_steps
    ref = OBSERVERS["current"](trainer.mpc.vessel, trainer.mpc.dt, trainer.observer_gain)
    for t in range(rec.num_steps):
        if t:
            ref.update(states[t - 1], actions[t - 1], states[t])
        sv, dv = calls["value"][t]
        sq, aq, dq = calls["q"][t]
        assert torch.equal(sv, ref.model_state(states[t])) and torch.equal(dv, ref.disturbance)
        assert torch.equal(sq, sv) and torch.equal(dq, dv) and torch.equal(aq, actions[t])
    assert float(ref.estimate.norm()) > 0  # the mission's current was seen


# ---------------------------------------------------------------------- run folders
SMALL = {
    "missions": 2,
    "mission": {"time_limit": 2.5},
    "mpc": {"horizon": HORIZON, "kkt_tol": 1e-6},
    # the paper's Q-learning (configs/q.yaml's learner): these tests are of its two solves a step
    "optimizer": {"name": "sgd", "lr": 3e-3, "max_grad_norm": 50.0, "schedule": {"kind": "constant", "gamma": 1.0}},
    "exploration": {"kind": "gaussian"},
    "trainer": {"method": "q"},
    # the tuned start: within a 2.5 s mission its tightened ellipses are in the horizon, so the
    # first update moves theta^h (at the default 3 they are out of reach and its gradient is 0)
    "theta": {"theta_h": 1.0},
    "evaluation": {"missions": 1, "workers": 1},
}


def small_config(**changes) -> Config:
    return validate_config({**SMALL, **changes})


def _no_wall_time(summary: dict) -> dict:
    return {k: v for k, v in summary.items() if k not in ("wall_time", "resources")}  # machine measurements


TIMING_COLUMNS = {"v_time", "q_time"}


def _steps_without_timing(folder: RunFolder) -> list[dict]:
    import csv

    rows = list(csv.DictReader((folder.metrics / "steps.csv").open()))
    return [{k: v for k, v in r.items() if k not in TIMING_COLUMNS} for r in rows]


def _missions_without_timing(folder: RunFolder) -> list[dict]:
    return [{k: v for k, v in m.items() if k != "wall_time"}
            for m in json.loads((folder.metrics / "missions.json").read_text())]


@pytest.fixture(scope="module")
def reference_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("runs") / "reference"
    run_experiment(small_config(), out, progress=False)
    return out


def test_run_folder_has_everything(reference_run):
    f = RunFolder(reference_run)
    summary = json.loads(f.summary.read_text())
    for key in ("mission_costs", "improvement_paper", "eval_cost_initial", "eval_cost_final", "improvement_eval",
                "wall_time", "solves_per_step", "collisions", "min_clearance"):
        assert key in summary
    assert len(summary["mission_costs"]) == 2
    assert summary["improvement_paper"] == pytest.approx(1 - summary["mission_costs"][1] / summary["mission_costs"][0])
    assert summary["improvement_eval"] == pytest.approx(
        1 - np.mean(summary["eval_cost_final"]) / np.mean(summary["eval_cost_initial"]))
    assert summary["improvement_eval_median"] == pytest.approx(
        np.median(1 - np.asarray(summary["eval_cost_final"]) / np.asarray(summary["eval_cost_initial"])))
    assert 2.0 <= summary["solves_per_step"] <= 2.5
    rss = summary["resources"]["rss_mb_after_mission"]
    assert sorted(rss) == ["1", "2"] and all(50 < v < 4000 for v in rss.values())
    assert validate_config(yaml.safe_load(f.config.read_text())) == small_config()
    assert sorted(p.name for p in f.checkpoints.glob("*.pt")) == ["mission_001.pt", "mission_002.pt"]
    assert not list(f.root.rglob("*.tmp*"))  # atomic writes leave no temporaries
    assert list(f.tb.glob("events.out.tfevents.*"))
    rows = _steps_without_timing(f)
    assert len(rows) == sum(summary["mission_steps"])
    assert {"delta", "theta_h_1_1", "v_status", "v_iterations", "cost_power", "s_x", "action_f1"} <= set(rows[0])
    ckpt = f.load_checkpoint(f.latest_checkpoint())
    assert {"theta", "optimizer", "exploration", "update", "records", "torch_rng", "env", "config"} <= set(ckpt)
    assert ckpt["env"]["wind"]["generator"].dtype == torch.uint8  # the plant's wind process state
    assert (f.records / "eval_initial_001.npz").exists() and (f.records / "eval_final_001.npz").exists()
    assert ckpt["theta"]["theta_h"].tolist() == summary["theta_h_final"]
    # theta^h before any update (the first step's record is after the first update)
    initial = build_mpc(small_config(), ts.Mission.paper(0)).theta.theta_h.tolist()
    after_first_update = [[float(rows[0][f"theta_h_{i}_{j}"]) for j in (1, 2)] for i in (1, 2, 3)]
    assert summary["theta_h_initial"] == initial != after_first_update
    # missions numbered from 1 in every file
    assert {r["mission"] for r in rows} == {"1", "2"}
    import csv

    assert [r["number"] for r in csv.DictReader((f.metrics / "missions.csv").open())] == ["1", "2"]
    assert [m["number"] for m in json.loads((f.metrics / "missions.json").read_text())] == [1, 2]
    assert [r["number"] for r in json.loads((f.metrics / "evaluation.json").read_text())["initial"]] == [1]
    assert sorted(p.name for p in f.records.glob("mission_*.npz")) == ["mission_001.npz", "mission_002.npz"]


def test_figures_are_written_and_not_blank(reference_run, tmp_path):
    from matplotlib.image import imread

    figs = sorted((reference_run / "figures").glob("*.png"))
    assert [p.name[0] for p in figs] == list("abcdef")
    for p in figs:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 20_000
        img = imread(p)
        assert img.shape[0] > 300 and img.shape[1] > 300
        assert float(img[..., :3].std()) > 0.05  # something is drawn
    # torchship-plot redraws them
    for p in figs:
        p.unlink()
    assert cli.plot_main([str(reference_run)]) == 0
    assert len(list((reference_run / "figures").glob("*.png"))) == 6


def test_same_seed_gives_the_same_summary(reference_run, tmp_path):
    run_experiment(small_config(), tmp_path / "again", progress=False, figures=False)
    a = json.loads((reference_run / "summary.json").read_text())
    b = json.loads((tmp_path / "again" / "summary.json").read_text())
    assert _no_wall_time(a) == _no_wall_time(b)
    assert _steps_without_timing(RunFolder(reference_run)) == _steps_without_timing(RunFolder(tmp_path / "again"))
    # ... and a different seed does not
    run_experiment(small_config(seed=1), tmp_path / "other", progress=False, figures=False)
    c = json.loads((tmp_path / "other" / "summary.json").read_text())
    assert c["mission_seeds"] != a["mission_seeds"] and c["mission_costs"] != a["mission_costs"]


def test_resume_after_a_crash_is_bit_identical(reference_run, tmp_path, monkeypatch):
    out = tmp_path / "crashed"
    crash_in_mission_2(monkeypatch, step=2)
    with pytest.raises(Crash):
        run_experiment(small_config(), out, progress=False, figures=False)
    monkeypatch.undo()
    f = RunFolder(out)
    assert f.latest_checkpoint().name == "mission_001.pt" and not f.summary.exists()
    # a second start without --resume refuses to overwrite the run
    with pytest.raises(ConfigError, match="resume"):
        run_experiment(small_config(), out, progress=False)
    run_experiment(small_config(), out, resume=True, progress=False, figures=False)
    ref = RunFolder(reference_run)
    a, b = json.loads(ref.summary.read_text()), json.loads(f.summary.read_text())
    assert _no_wall_time(a) == _no_wall_time(b)
    assert _steps_without_timing(ref) == _steps_without_timing(f)
    assert _missions_without_timing(ref) == _missions_without_timing(f)
    # memory after each mission, mission 1's measured before the crash (kept in the checkpoint)
    assert sorted(b["resources"]["rss_mb_after_mission"]) == ["1", "2"]
    ta = ref.load_checkpoint(ref.latest_checkpoint())["theta"]
    tb = f.load_checkpoint(f.latest_checkpoint())["theta"]
    assert all(torch.equal(ta[k], tb[k]) for k in ta)
    # the resumed run must not change its configuration (except growing 'missions')
    with pytest.raises(ConfigError, match="differs"):
        run_experiment(small_config(seed=3), out, resume=True, progress=False)


# ---------------------------------------------------------------------- configuration
@pytest.mark.parametrize("raw,field,allowed", [
    ({"optimizer": {"lr": -1.0}}, "optimizer.lr", "> 0"),
    ({"optimizer": {"name": "adagrad"}}, "optimizer.name", "'sgd'"),
    ({"missions": 0}, "missions", ">= 1"),
    ({"mpc": {"horizon": 1.5}}, "mpc.horizon", "integer >= 2"),
    ({"theta": {"theta_h": -0.1}}, "theta.theta_h", ">= 0"),
    ({"theta": {"input_weights": [1.0, 0.0, 1.0]}}, "theta.input_weights", "> 0"),
    ({"theta": {"state_weights": [1.0, 2.0]}}, "theta.state_weights", "6 numbers"),
    ({"theta": {"learn": ["theta_h", "speed"]}}, "theta.learn", "distinct names"),
    ({"trainer": {"gamma": 1.5}}, "trainer.gamma", "<= 1"),
    ({"trainer": {"reuse_value_solve": "yes"}}, "trainer.reuse_value_solve", "true or false"),
    ({"exploration": {"decay": 0.0}}, "exploration.decay", "> 0"),
    ({"optimizer": {"max_grad_norm": -2}}, "optimizer.max_grad_norm", "null"),
    ({"mission": {"time_limit": float("nan")}}, "mission.time_limit", "number >= 0.5"),
    ({"optimizer": {"learning_rate": 0.1}}, "optimizer.learning_rate", "optimizer.lr"),
    ({"mpc": 3}, "mpc", "mapping"),
    ({"optimizer": {"lr": {"theta_h": 0.0}}}, "optimizer.lr.theta_h", "> 0"),
    ({"optimizer": {"lr": {"speed": 1e-3}}}, "optimizer.lr", "unknown part"),
    ({"theta": {"learn": ["theta_h", "state_weights"]}, "optimizer": {"lr": {"theta_h": 1e-3}}},
     "optimizer.lr", "state_weights"),
    ({"trainer": {"observer_gain": 1.5}}, "trainer.observer_gain", "<= 1"),
    ({"trainer": {"observer_gain": None}}, "trainer.observer_gain", "trainer.observer: none"),
    ({"trainer": {"observer": "kalman"}}, "trainer.observer", "'current', 'additive', 'none'"),
    ({"mpc": {"restart_progress": 0.0}}, "mpc.restart_progress", "> 0 (metres)"),
    ({"trainer": {"terminal_position_weights": [1.0, -1.0, 0.0]}}, "trainer.terminal_position_weights", ">= 0"),
    ({"theta": {"terminal_distance_weights": [1.0, 2.0]}}, "theta.terminal_distance_weights", "3 numbers"),
    ({"theta": {"terminal_smoothing": 0.0}}, "theta.terminal_smoothing", "> 0"),
    ({"optimizer": {"schedule": {"gamma": 1.5}}}, "optimizer.schedule.gamma", "> 0 and <= 1"),
    ({"optimizer": {"schedule": {"every": "steps"}}}, "optimizer.schedule.every", "'missions', 'updates'"),
    ({"optimizer": {"schedule": {"kind": "cosine"}}}, "optimizer.schedule.kind", "'constant', 'exponential', 'step'"),
    ({"optimizer": {"schedule": {"parts": {"theta_h": {"step_size": 0}}}}},
     "optimizer.schedule.parts.theta_h.step_size", "integer >= 1"),
    ({"optimizer": {"schedule": {"parts": {"speed": {"gamma": 0.5}}}}}, "optimizer.schedule.parts", "theta_h"),
    ({"optimizer": {"schedule": {"decay": 0.5}}}, "optimizer.schedule", "unknown field"),
    ({"trainer": {"method": "ppo"}}, "trainer.method", "'q', 'lstdq'"),
    ({"trainer": {"lstd": {"ridge": 0.0}}}, "trainer.lstd.ridge", "> 0"),
    ({"trainer": {"lstd": {"batch_size": 0}}}, "trainer.lstd.batch_size", "integer >= 1"),
    ({"trainer": {"lstd": {"max_step_norm": -1.0}}}, "trainer.lstd.max_step_norm", "null"),
    ({"trainer": {"method": "lstdq"}, "optimizer": {"name": "adam"}}, "optimizer.name", "sgd"),
    # an older run folder's field: the error says what replaced it
    ({"trainer": {"terminal_position_scale": 10.0}}, "trainer.terminal_position_scale", "terminal_position_weights"),
])
def test_bad_config_values_name_the_field(raw, field, allowed):
    with pytest.raises(ConfigError) as err:
        validate_config(raw)
    msg = str(err.value)
    assert field in msg and allowed in msg, msg


def test_config_files_and_cli(tmp_path, capsys):
    (tmp_path / "c.toml").write_text('missions = 3\n[optimizer]\nname = "adam"\nlr = 0.01\n')
    (tmp_path / "c.yaml").write_text("missions: 3\noptimizer: {name: adam, lr: 0.01}\n")
    assert load_config(tmp_path / "c.toml") == load_config(tmp_path / "c.yaml") == validate_config(
        {"missions": 3, "optimizer": {"name": "adam", "lr": 0.01}})
    assert cli.main(["--print-config"]) == 0
    printed = capsys.readouterr().out
    assert validate_config(yaml.safe_load(printed)) == validate_config()  # every default, loadable
    assert cli.main(["--config", str(tmp_path / "c.toml"), "--seed", "4", "--print-config"]) == 0
    cfg = yaml.safe_load(capsys.readouterr().out)
    assert cfg["seed"] == 4 and cfg["missions"] == 3 and cfg["optimizer"]["name"] == "adam"
    (tmp_path / "bad.yaml").write_text("optimizer: {lr: -1}\n")
    assert cli.main(["--config", str(tmp_path / "bad.yaml"), "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert "optimizer.lr" in err and "> 0" in err
    assert not (tmp_path / "r").exists()


def test_mission_seeds_follow_the_seed_and_the_paper_setup():
    train, evals = mission_seeds(0, 7, 3)
    assert len(set(train)) == 7 and len(evals) == 3 and not set(train) & set(evals)
    assert mission_seeds(0, 9, 3)[0][:7] == train and mission_seeds(0, 7, 3)[1] == evals  # prefix-stable
    assert mission_seeds(1, 7, 3)[0] != train
    missions, _ = build_missions(validate_config())
    assert len(missions) == 7
    p = ts.Mission.paper(0)
    for m in missions:  # same start, target and obstacles; current and wind per mission
        assert torch.equal(m.start, p.start) and torch.equal(m.target, p.target)
        assert list(m.obstacles) == list(p.obstacles)
    assert len({json.dumps(m.current.to_dict()) for m in missions}) == 7


def test_per_part_learning_rates_give_one_group_per_part():
    cfg = validate_config({"theta": {"learn": ["theta_h", "state_weights", "terminal"]},
                           "optimizer": {"lr": {"theta_h": 1e-3, "state_weights": 2e-6, "terminal": 3e-5}}})
    mpc = build_mpc(cfg, ts.Mission.paper(0))
    opt = build_optimizer(cfg, mpc)
    groups = {g["part"]: g for g in opt.param_groups}
    assert {k: g["lr"] for k, g in groups.items()} == {"theta_h": 1e-3, "state_weights": 2e-6, "terminal": 3e-5}
    assert groups["terminal"]["params"] == [mpc.theta.terminal_cost.weights, mpc.theta.terminal_cost.distance_weights]
    # one number is every learned part's rate
    cfg = validate_config({"theta": {"learn": ["theta_h", "omega"]}, "optimizer": {"lr": 0.01}})
    opt = build_optimizer(cfg, build_mpc(cfg, ts.Mission.paper(0)))
    assert [(g["part"], g["lr"]) for g in opt.param_groups] == [("theta_h", 0.01), ("omega", 0.01)]


def _lrs(trainer) -> dict:
    return {g["part"]: g["lr"] for g in trainer.optimizer.param_groups}


def test_the_schedule_sets_each_parts_lr_per_mission_and_survives_a_checkpoint():
    """optimizer.schedule: exponential for every part, a step schedule for the terminal cost;
    lr after k missions = lr * factor(k); the scheduler is in the checkpoint, and a trainer
    restored from it continues with the same rates and theta."""
    import io

    cfg = small_config(optimizer={"lr": {"theta_h": 1e-3, "terminal": 1e-4}, "schedule": {
        "kind": "exponential", "gamma": 0.5, "parts": {"terminal": {"kind": "step", "gamma": 0.1, "step_size": 2}}}})
    assert cfg.optimizer.schedule["parts"]["terminal"] == {"kind": "step", "gamma": 0.1, "step_size": 2}
    trainer, _ = build_trainer(cfg)
    assert _lrs(trainer) == {"theta_h": 1e-3, "terminal": 1e-4}
    trainer.train(max_missions=1)
    assert _lrs(trainer) == {"theta_h": 1e-3 * 0.5, "terminal": 1e-4}  # step: 0.1^(1 // 2) = 1
    buf = io.BytesIO()
    torch.save(trainer.state_dict(), buf)
    buf.seek(0)
    resumed, _ = build_trainer(cfg)
    resumed.load_state_dict(torch.load(buf, weights_only=True))
    assert _lrs(resumed) == _lrs(trainer) and resumed.lr_scheduler.last_epoch == 1
    for t in (trainer, resumed):
        t.train()
        assert _lrs(t) == {"theta_h": 1e-3 * 0.25, "terminal": 1e-4 * 0.1}
    assert all(torch.equal(a, b) for a, b in zip(trainer.mpc.theta.parameters(), resumed.mpc.theta.parameters()))
    # per update: the factor's k counts the applied updates
    cfg = small_config(missions=1, mission={"time_limit": 1.5},
                       optimizer={"lr": 1e-3, "schedule": {"every": "updates", "kind": "exponential", "gamma": 0.9}})
    trainer, _ = build_trainer(cfg)
    (rec,) = trainer.train()
    k = rec.updates["applied"]
    assert k >= 2 and trainer.lr_scheduler.last_epoch == k
    assert _lrs(trainer) == pytest.approx({"theta_h": 1e-3 * 0.9 ** k, "terminal": 1e-3 * 0.9 ** k}, rel=1e-15)


def test_trainer_method_builds_the_learner():
    from torchship.rl import LstdQLearningUpdate, QLearningUpdate

    trainer, _ = build_trainer(small_config())
    assert type(trainer.update) is QLearningUpdate and trainer.update.max_grad_norm == 50.0
    cfg = small_config(trainer={"method": "lstdq", "lstd": {"buffer_size": 64, "batch_size": 8, "update_every": 4,
                                                            "ridge": 0.5, "max_step_norm": None}})
    trainer, _ = build_trainer(cfg)
    upd = trainer.update
    assert isinstance(upd, LstdQLearningUpdate) and upd.optimizer is trainer.optimizer
    assert (upd.buffer_size, upd.batch_size, upd.update_every, upd.ridge, upd.max_step_norm) == (64, 8, 4, 0.5, None)
    assert torch.equal(upd.generator.get_state(), build_trainer(cfg)[0].update.generator.get_state())  # seeded
    other = build_trainer(small_config(seed=1, trainer=cfg.trainer.model_dump()))[0].update.generator.get_state()
    assert not torch.equal(upd.generator.get_state(), other)
    opt = torch.optim.SGD([trainer.mpc.theta.theta_h], lr=0.1)
    with pytest.raises(ValueError, match="optimizer"):
        QLearningTrainer(trainer.mpc, trainer.missions, opt, update=upd)


def test_terminal_controller_scales_terminal_and_sets_position_weights():
    mpc = build_mpc(validate_config(), ts.Mission.paper(0))
    term = mpc.clone()
    sync_terminal_controller(term, mpc, 10.0, torch.tensor([4.0, 0.5, 0.25], dtype=DT))
    torch.testing.assert_close(term.theta.terminal_cost.weights, 10 * mpc.theta.terminal_cost.weights)
    torch.testing.assert_close(term.theta.terminal_cost.distance_weights, mpc.theta.terminal_cost.distance_weights)
    torch.testing.assert_close(term.theta.state_weights[:, :2], torch.tensor([[4.0] * 2, [0.5] * 2, [0.25] * 2], dtype=DT))
    torch.testing.assert_close(term.theta.state_weights[:, 2:], mpc.theta.state_weights[:, 2:])
    torch.testing.assert_close(term.theta.theta_h, mpc.theta.theta_h)


def test_parallel_evaluation_gives_the_same_records(tmp_path):
    cfg = small_config(missions=1, evaluation={"missions": 2, "workers": 1})
    trainer, evals = build_trainer(cfg)
    trainer.train()
    theta0 = {k: v.detach().clone() for k, v in build_trainer(cfg)[0].mpc.theta.state_dict().items()}
    thetas = {"initial": theta0, "final": trainer.mpc.theta.state_dict()}
    serial = evaluate(cfg, trainer, evals, thetas, workers=1, progress=False)
    parallel = evaluate(cfg, trainer, evals, thetas, workers=2, progress=False)
    for a_list, b_list in zip(serial, parallel):
        for a, b in zip(a_list, b_list):
            assert a.index == b.index and a.cost == b.cost  # bit-identical
            assert [s.action for s in a.steps] == [s.action for s in b.steps]


@pytest.mark.parametrize("start", ["spawn", "fork"])
def test_a_run_evaluating_beside_its_training_equals_the_serial_run(tmp_path, start):
    """evaluation.workers = 2: the initial theta's missions run in a worker while the trainer
    trains (one in flight), the learned theta's after it; the results are the serial run's,
    with workers spawned or forked (torchship-train's, after the solver is compiled)."""
    cfg = small_config(missions=2, evaluation={"missions": 2, "workers": 2})
    parallel = run_experiment(cfg, tmp_path / "parallel", progress=False, figures=False, worker_start=start)
    serial = run_experiment(small_config(missions=2, evaluation={"missions": 2, "workers": 1}), tmp_path / "serial",
                            progress=False, figures=False)
    assert _no_wall_time(parallel) == _no_wall_time(serial)
    assert parallel["eval_cost_initial"] != parallel["eval_cost_final"]  # two thetas, both evaluated


def test_evaluation_pool_start_method_is_checked():
    from trainers.evaluation import EvaluationPool

    with pytest.raises(ValueError, match="start_method must be 'spawn' or 'fork'"):
        EvaluationPool(small_config(missions=1), [], 2, start_method="forkserver")


def test_evaluation_pool_queues_longest_first():
    """``longest_first_by``: the missions in the order of that theta's wall times, longest first,
    the missions it has not finished before them."""
    from types import SimpleNamespace

    from trainers.evaluation import EvaluationPool

    pool = EvaluationPool(small_config(missions=1), [ts.Mission.paper(s) for s in range(3)], 2)
    try:
        pool._out = {("initial", 0): SimpleNamespace(wall_time=1.0), ("initial", 2): SimpleNamespace(wall_time=3.0)}
        theta = {"theta_h": torch.ones(2)}
        pool.add("final", theta, longest_first_by="initial")
        pool.add("plain", theta)
        assert [(n, i) for n, i, _ in pool._queued] == [("final", 1), ("final", 2), ("final", 0),
                                                         ("plain", 0), ("plain", 1), ("plain", 2)]
    finally:
        pool.close()


def test_a_failed_solve_falls_back_on_the_last_converged_plan():
    """pi after a failed solve: the last converged plan's next input while it lasts (shifted by
    the steps since), then the failed iterate's first input, mid-range thrust if that is not
    finite; a converged solve is the new plan."""
    import dataclasses

    trainer = make_trainer([mission()])
    mpc = trainer.mpc
    good = mpc.value(torch.tensor(NEAR_OBSTACLE, dtype=DT), warm_start=None)
    assert good.ok
    a, source, plan, age = trainer._act(good, None, 0)
    assert source == "solve" and age == 0 and torch.equal(a, good.action.detach())
    assert torch.equal(plan, good.inputs[0].detach())
    failed = dataclasses.replace(good, status="max_iter", action=good.action.detach() * 0.5)
    for k in range(1, HORIZON):
        a, source, plan, age = trainer._act(failed, plan, age)
        assert (source, age) == ("plan", k) and torch.equal(a, good.inputs[0, k].detach())
    a, source, plan, age = trainer._act(failed, plan, age)  # the plan is used up
    assert source == "iterate" and torch.equal(a, failed.action)
    nan = dataclasses.replace(failed, action=torch.full((3,), float("nan"), dtype=DT))
    a, source, _, _ = trainer._act(nan, None, 0)
    lo, hi = mpc.vessel.a_min, mpc.vessel.a_max
    assert source == "mid-range" and torch.equal(a, 0.5 * (lo + hi))
    # the mission records where each applied policy came from
    (rec,) = trainer.train()
    assert all(s.policy_source == ("solve" if s.v_status == "converged" else s.policy_source) for s in rec.steps)
    assert {s.policy_source for s in rec.steps} <= {"solve", "plan", "iterate", "mid-range"}
    assert "policy_source" in rec.steps[0].scalars()


def test_scientific_notation_reads_as_a_number_in_yaml_and_toml(tmp_path):
    """PyYAML's YAML 1.1 resolver reads 1e-4 (no dot) as a string; the loader reads it as YAML
    1.2 and TOML do."""
    (tmp_path / "c.yaml").write_text("optimizer:\n  lr: {theta_h: 1e-4, terminal: 2E-5}\nmission: {time_limit: 1e2}\n")
    (tmp_path / "c.toml").write_text("[optimizer.lr]\ntheta_h = 1e-4\nterminal = 2E-5\n[mission]\ntime_limit = 1e2\n")
    for name in ("c.yaml", "c.toml"):
        cfg = load_config(tmp_path / name)
        assert cfg.optimizer.lr == {"theta_h": 1e-4, "terminal": 2e-5} and cfg.mission.time_limit == 100.0
    (tmp_path / "s.yaml").write_text("optimizer: {name: '1e-4'}\n")  # quoted: still a string
    with pytest.raises(ConfigError, match="optimizer.name: must be one of"):
        load_config(tmp_path / "s.yaml")


def test_every_invalid_field_is_reported_at_once(tmp_path, capsys):
    (tmp_path / "bad.yaml").write_text(
        "missions: 0\nmpc: {horizon: 1.5}\noptimizer: {lr: {theta_h: -1}, learning_rate: 3}\n"
        "theta: {omega: [1, 2, 3]}\ntrainer: {observe_in_learning: 1}\n")
    with pytest.raises(ConfigError) as err:
        load_config(tmp_path / "bad.yaml")
    lines = str(err.value).splitlines()
    assert lines[0] == f"{tmp_path / 'bad.yaml'}: 6 invalid configuration fields:"
    assert [line.split(":")[0].strip() for line in lines[1:]] == [
        "missions", "mpc.horizon", "theta.omega", "optimizer.lr.theta_h", "optimizer.learning_rate",
        "trainer.observe_in_learning"]
    assert "  optimizer.lr.theta_h: must be a number > 0, got -1" in lines
    assert "  trainer.observe_in_learning: must be true or false, got 1" in lines
    assert cli.main(["--config", str(tmp_path / "bad.yaml"), "--out", str(tmp_path / "r")]) == 2
    assert "6 invalid configuration fields" in capsys.readouterr().err and not (tmp_path / "r").exists()


def test_a_missing_config_file_is_a_clear_error(tmp_path, capsys):
    assert cli.main(["--config", str(tmp_path / "nope.yaml"), "--out", str(tmp_path / "r")]) == 2
    assert capsys.readouterr().err.strip() == f"torchship-train: error: {tmp_path / 'nope.yaml'}: no such configuration file"
    (tmp_path / "list.yaml").write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="must hold a table/mapping"):
        load_config(tmp_path / "list.yaml")


def test_the_defaults_are_the_schema_models():

    cfg = validate_config()
    assert cfg == Config() and cfg.optimizer.lr["theta_h"] == 0.3
    assert cfg.trainer.method == "pathwise" and cfg.optimizer.name == "adam"
    assert cfg.theta.learn == ["theta_h", "terminal"] and cfg.evaluation.model_dump() == {"missions": 16, "workers": 2}
    # strict types: a quoted number, a 0/1 for a boolean are errors, an int for a real is fine
    with pytest.raises(ConfigError, match="mission.time_limit: must be a number >= 0.5, got '100'"):
        validate_config({"mission": {"time_limit": "100"}})
    assert validate_config({"mission": {"time_limit": 100}}).mission.time_limit == 100.0


def test_the_experiments_mpc_and_the_librarys_are_named_for_what_they_are():
    from trainers.build import experiment_mpc

    mission = ts.Mission.paper(0)
    exp, lib = experiment_mpc(mission), ts.ScenarioTreeMPC.paper(mission)
    built = build_mpc(validate_config(), mission)
    # the experiment's MPC is the configuration's defaults, bit for bit ...
    assert all(torch.equal(a, b) for a, b in zip(exp.theta.state_dict().values(), built.theta.state_dict().values()))
    assert (exp.settings, exp.restart_progress) == (built.settings, built.restart_progress)
    # ... on the library's problem, with another theta and tolerance
    assert (exp.tree.horizon, exp.dt, exp.tree.num_scenarios) == (lib.tree.horizon, lib.dt, lib.tree.num_scenarios)
    assert float(exp.theta.theta_h.detach().max()) == 3.0 and float(lib.theta.theta_h.detach().max()) == 0.2
    assert float(exp.theta.omega.detach().max()) == 100.0 and float(lib.theta.omega.detach().max()) == 1000.0
    assert exp.settings.kkt_tol == 1e-5 and lib.settings.kkt_tol == 1e-6


# ---------------------------------------------------------------------- the front door
def test_help_is_plain_text_and_explains_every_option(capsys):
    with pytest.raises(SystemExit) as exit_:
        cli.main(["--help"])
    assert exit_.value.code == 0
    text = capsys.readouterr().out
    assert "``" not in text and ":mod:" not in text and ":class:" not in text  # no Sphinx markup
    assert "theta^h" in text and "terminal cost's weights" in text  # what the default learns
    for option in ("--config", "--print-config", "--seed", "--missions", "--out", "--resume", "--redo-evaluation",
                   "--no-progress"):
        line = next(ln for ln in text.splitlines() if ln.strip().startswith(option))
        assert len(line.split(maxsplit=2)) >= 2, line  # each with its explanation
    assert "torchship-train --resume" in text and "130" in text


def test_help_takes_its_numbers_from_the_defaults(capsys):
    with pytest.raises(SystemExit):
        cli.main(["--help"])
    text = " ".join(capsys.readouterr().out.split())  # argparse rewraps nothing here, but be safe
    cfg = validate_config()
    assert f"over {cfg.missions} training missions" in text
    assert f"on {cfg.evaluation.missions} further missions" in text
    assert f"(default {cfg.missions};" in text and "configs/quick.yaml" in text and "--set" in text


def test_print_config_explains_every_key(capsys):
    from trainers.config import field_descriptions

    notes = field_descriptions()
    assert all(notes.values()), [k for k, v in notes.items() if not v]  # every field says what it is
    assert cli.main(["--print-config"]) == 0
    printed = capsys.readouterr().out
    assert validate_config(yaml.safe_load(printed)) == validate_config()  # the comments change nothing
    commented, path = set(), []
    for line in printed.splitlines():
        key = line.split(":")[0]
        if line.startswith("#") or not key.strip() or " " in key.strip():
            continue
        depth = (len(key) - len(key.lstrip())) // 2
        path = [*path[:depth], key.strip()]
        dotted = ".".join(path)
        if dotted in notes:
            assert line.endswith(f"  # {notes[dotted]}"), line
            commented.add(dotted)
    assert commented == set(notes)  # one comment per key of the schema, none missing


def test_set_overrides_values_by_dotted_key(tmp_path, capsys):
    (tmp_path / "c.yaml").write_text("missions: 3\nmpc: {horizon: 10}\n")
    assert cli.main(["--config", str(tmp_path / "c.yaml"), "--set", "mpc.horizon=6", "--set",
                     "exploration.sigma=[0.1, 0.2, 0.2]", "--set", "mpc.fallback=none", "--print-config"]) == 0
    cfg = yaml.safe_load(capsys.readouterr().out)
    assert cfg["missions"] == 3 and cfg["mpc"]["horizon"] == 6 and cfg["exploration"]["sigma"] == [0.1, 0.2, 0.2]
    assert cfg["mpc"]["fallback"] == "none"
    for bad, named in (("mpc.horizn=6", "mpc.horizn: unknown field"), ("mpc.horizon=two", "mpc.horizon: must be"),
                       ("mpc.horizon", "'mpc.horizon': an override is key=value")):
        assert cli.main(["--set", bad, "--out", str(tmp_path / "r")]) == 2
        assert named in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


def test_a_failed_run_says_what_failed_and_how_to_go_on(tmp_path, capsys, monkeypatch):
    import trainers.run as run

    out = tmp_path / "r"

    def diverging(cfg, folder, **kwargs):
        Path(folder).mkdir()
        raise RuntimeError("the plant diverged (non-finite state) from s = [...]\nmore detail")

    monkeypatch.setattr(run, "run_experiment", diverging)
    assert cli.main(["--out", str(out)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"torchship-train: the run failed: RuntimeError: the plant diverged (non-finite state) from "
                   f"s = [...] (its traceback in {out / 'error.log'}); the run folder keeps every completed "
                   f"mission: torchship-train --resume {out} continues"]
    log = (out / "error.log").read_text()
    assert log.startswith("Traceback") and "more detail" in log


def test_resume_into_another_folder_is_an_error(tmp_path, capsys):
    run, other = tmp_path / "run", tmp_path / "other"
    assert cli.main(["--resume", str(run), "--out", str(other)]) == 2
    err = capsys.readouterr().err
    assert f"--resume continues the run in {run} itself; --out {other} cannot move it" in err
    assert not other.exists()
    assert cli.main(["--resume", str(run), "--set", "mpc.horizon=6"]) == 2
    assert "--config, --set and --seed cannot change it" in capsys.readouterr().err


def test_the_console_and_figure_f_state_one_headline_with_one_interval():
    from torchship import plotting
    from trainers.report import mean_ci, result_text

    ji, jf = [2600.0, 2700.0, 3100.0, 2500.0, 2900.0], [2550.0, 2720.0, 2500.0, 2500.0, 3300.0]
    summary = {"mission_costs": [2700.0, 2600.0], "collisions": 0, "eval_cost_initial": ji, "eval_cost_final": jf,
               "improvement_eval": 1 - np.mean(jf) / np.mean(ji), "improvement_eval_median": 0.0,
               "eval_arrived_initial": [True] * 5, "eval_arrived_final": [True] * 5}
    text = result_text(summary, "run")
    fig = plotting.plot_performance([2700.0, 2600.0], evaluation={"initial": ji, "learned": jf})
    figure_text = " ".join(t.get_text() for t in fig.axes[1].texts)
    headline = next(line for line in text.splitlines() if line.strip().startswith("improvement"))
    number = headline.split("improvement")[1].split(" of the mean J")[0].strip()  # "-0.9 % [-6.6, +4.4] %"
    assert "[" in number and f"improvement of the mean J {number.split(' [')[0]}, bootstrap 95 % interval " \
        f"[{number.split(' [')[1]}" in figure_text
    assert "lower is better" in text and "> 0: the learned theta is cheaper" in headline
    assert "lower J is better" in figure_text
    assert "time limit" not in text  # all arrived
    summary["eval_arrived_final"] = [True, False, True, True, True]
    assert "learned theta 4/5 (the rest stopped at the time limit)" in result_text(summary, "run")
    # two missions: the interval of a mean stays within the costs (a t-interval went below 0)
    lo, hi = mean_ci([900.0, 5800.0])
    assert 900.0 <= lo <= hi <= 5800.0


def test_the_summary_says_how_to_read_it(reference_run):
    summary = json.loads((reference_run / "summary.json").read_text())
    assert "lower is better" in summary["how_to_read"]["J"]
    assert "> 0" in summary["how_to_read"]["improvement_eval"]
    from trainers.report import improvement_ci

    ci = improvement_ci(summary["eval_cost_initial"], summary["eval_cost_final"])
    assert summary["improvement_eval_ci95"] == (None if ci is None else list(ci))


def test_the_evaluation_bar_has_a_total_from_the_missions_steps_and_an_eta(capsys):
    from trainers.callbacks import EvaluationProgress

    bar = EvaluationProgress(4, True, "evaluation", steps_per_mission=[40, 60], initial_steps=25)
    assert bar.bar.total == 4 * 50 and bar.bar.n == 25
    assert bar.bar.format_dict["initial"] == 25  # steps counted before the bar: not in its rate
    bar.steps(5)
    bar.mission_done(30)  # a short one: the estimate follows
    assert bar.bar.total == round(30 + 3 * (40 + 60 + 30) / 3)
    text = str(bar.bar)
    assert f"30/{bar.bar.total}" in text and "<" in text and "missions 1/4" in text  # count of total, ETA
    bar.close()
    unknown = EvaluationProgress(2, True)  # no training missions to estimate from: a plain count
    assert unknown.bar.total is None
    unknown.close()


def test_a_first_run_says_the_solver_compiles(tmp_path, monkeypatch):
    import trainers.run as run

    said = []
    monkeypatch.setattr(run, "solver_kernels_cached", lambda: False)

    def stop(cfg):
        raise RuntimeError("stop before the run")

    monkeypatch.setattr(run, "build_trainer", stop)
    with pytest.raises(RuntimeError, match="stop before"):
        run.run_experiment(validate_config({"missions": 1}), tmp_path / "r", log=said.append, figures=False)
    assert said == ["compiling the solver's kernels (first run only) ..."]
    monkeypatch.setattr(run, "solver_kernels_cached", lambda: True)
    said.clear()
    with pytest.raises(RuntimeError, match="stop before"):
        run.run_experiment(validate_config({"missions": 1}), tmp_path / "r2", log=said.append, figures=False)
    assert said == []


def test_the_kernel_cache_check_looks_where_numba_caches(tmp_path, monkeypatch):
    import numba

    from trainers.run import solver_kernels_cached

    monkeypatch.setattr(numba.config, "CACHE_DIR", str(tmp_path))
    assert not solver_kernels_cached()
    (tmp_path / "work" / "torchship").mkdir(parents=True)
    (tmp_path / "work" / "torchship" / "sqp._kernel-1.py311.nbi").write_bytes(b"")
    assert solver_kernels_cached()


def test_the_result_is_a_short_human_readable_report(reference_run):
    from trainers.report import format_duration, improvement_ci, mean_ci, result_text

    summary = json.loads((reference_run / "summary.json").read_text())
    text = result_text(summary, reference_run, learned=["theta_h", "terminal"])
    assert text.splitlines()[0] == f"Result ({reference_run})"
    assert "theta^h and the terminal weights over 2 training mission(s)" in text
    assert "improvement" in text and "collisions" in text and "wall time" in text
    assert "{" not in text and len(text.splitlines()) <= 12  # no JSON, no 16 digits
    assert format_duration(42.4) == "42 s" and format_duration(192) == "3 min 12 s"
    lo, hi = mean_ci([1.0, 2.0, 3.0])
    assert lo < 2.0 < hi and mean_ci([1.0]) is None
    lo, hi = improvement_ci([100.0, 200.0, 300.0, 400.0], [90.0, 170.0, 280.0, 330.0])
    assert 0.0 < lo < 1 - 870 / 1000 < hi < 0.3


def test_the_training_bar_is_the_distance_to_the_target(capsys):
    from types import SimpleNamespace

    from trainers.callbacks import ProgressBar

    m = ts.Mission.paper(0)
    bar = ProgressBar(7)
    bar.on_mission_start(None, 0, m)
    d0 = float(torch.linalg.vector_norm(m.start[:2] - m.target)) - m.target_radius
    assert bar.bar.total == pytest.approx(d0, abs=0.05)
    closer = (m.start[:2] + 0.25 * (m.target - m.start[:2])).tolist()
    bar.on_step(None, SimpleNamespace(cost=10.0, theta_h=[[1.0, 1.0]], delta=0.1, step=0, phase="learn",
                                      state=closer + [0.0] * 4))
    assert bar.bar.n == pytest.approx(0.25 * (d0 + m.target_radius), abs=0.05)
    bar.close()
    assert "mission 1/7" in capsys.readouterr().err


def test_resuming_a_finished_run_does_nothing_unless_asked(reference_run, tmp_path):
    import shutil

    out = tmp_path / "finished"
    shutil.copytree(reference_run, out)
    before = (out / "summary.json").read_text()
    said = []
    summary = run_experiment(small_config(), out, resume=True, progress=False, log=said.append)
    assert said == [f"{out}: the run is complete (2 of 2 training missions, evaluated); nothing to do "
                    "(--redo-evaluation evaluates again, --missions N > 2 trains on)"]
    assert (out / "summary.json").read_text() == before and summary == json.loads(before)
    said.clear()
    again = run_experiment(small_config(), out, resume=True, progress=False, figures=False, redo_evaluation=True,
                           log=said.append)
    assert said == [f"resuming {out}: all 2 training missions done: the evaluation only"]
    assert _no_wall_time(again) == _no_wall_time(json.loads(before))


def test_the_riccati_options_reach_the_mpc_and_its_qp_backend():
    cfg = validate_config({"mpc": {"horizon": 6, "riccati": {"max_iter": 7, "jam_window": 0, "rescue": False}}})
    mpc = build_mpc(cfg, ts.Mission.paper(0))
    assert (mpc.riccati.max_iter, mpc.riccati.jam_window, mpc.riccati.rescue) == (7, 0, False)
    assert mpc.riccati.push == validate_config().mpc.riccati.push  # the rest: the settings' defaults
    with torch.no_grad():
        mpc.value(torch.zeros(6, dtype=torch.float64))
    (sub,) = mpc._subproblems.values()
    assert sub.backend.settings == mpc.riccati and sub.backend.rescue is None
    with pytest.raises(ConfigError, match=r"mpc\.riccati\.max_iter"):
        validate_config({"mpc": {"riccati": {"max_iter": 0}}})


def test_a_run_with_workers_draws_its_figures_there_and_never_loads_matplotlib(tmp_path):
    """With evaluation workers, figures (a)-(e) are drawn in one of them while the other
    evaluates and (f) after the summary: all six are there, and the run's own process has not
    imported matplotlib (a fresh interpreter, as torchship-train is)."""
    import subprocess
    import sys

    out = tmp_path / "run"
    code = (
        "import json, sys\n"
        "from trainers.run import run_experiment\n"
        f"cfg = {{**json.loads({json.dumps(json.dumps(SMALL))}), 'evaluation': {{'missions': 2, 'workers': 2}}}}\n"
        f"run_experiment(cfg, {str(out)!r}, progress=False, worker_start='fork')\n"
        "print('matplotlib' in sys.modules)\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip().splitlines()[-1] == "False"
    from torchship.plotting import FIGURE_NAMES

    assert sorted(p.name for p in (out / "figures").glob("*.png")) == sorted(FIGURE_NAMES)
