"""Injected faults: QP solves that return NaN or raise, a plant step that diverges, a checkpoint
cut short.  The run keeps going or stops with a message saying what happened, theta never takes a
NaN, nothing already written is lost, and ``--resume`` picks up."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from torchship.environment import ShipEnv
from torchship.mpc.backends.riccati import RiccatiBackend
from torchship.mpc.subproblem import QPSubproblem
from torchship.vessel import CyberShip2
from trainers.build import build_trainer
from trainers.config import validate_config
from trainers.run import run_experiment
from trainers.run_folder import RunFolder

TINY = {"mission": {"time_limit": 6.0}, "mpc": {"horizon": 6}, "evaluation": {"missions": 0}}


def _finite_thetas(records) -> bool:
    return all(np.isfinite(np.asarray(s.theta_h)).all() for r in records for s in r.steps)


def _train_with_faults(monkeypatch, cls, every: int, fault):
    """Two tiny training missions with ``cls.solve``'s every ``every``-th call replaced by
    ``fault(real_solve, *args)``; the faults must be hit and theta stay finite throughout."""
    real, calls = cls.solve, [0]

    def solve(self, *args, **kwargs):
        calls[0] += 1
        if calls[0] % every:
            return real(self, *args, **kwargs)
        return fault(lambda: real(self, *args, **kwargs))

    monkeypatch.setattr(cls, "solve", solve)
    trainer, _ = build_trainer(validate_config({**TINY, "missions": 2}))
    trainer.train()
    assert calls[0] >= 2 * every and len(trainer.records) == 2  # the faults were hit, the run went on
    assert _finite_thetas(trainer.records)
    assert all(bool(torch.isfinite(p).all()) for p in trainer.mpc.theta.parameters())
    assert trainer.update.counts["nonfinite_theta"] == 0
    return trainer


def test_qp_solves_returning_nan_leave_theta_finite(monkeypatch):
    def nan_plan(solve):
        res = solve()
        return dataclasses.replace(res, X=np.full_like(res.X, np.nan))

    _train_with_faults(monkeypatch, QPSubproblem, 13, nan_plan)


def test_a_qp_solver_that_raises_is_a_failed_qp_and_the_run_goes_on(monkeypatch):
    """A backend's internal error (numerical, as a LinAlgError or a ZeroDivisionError in its
    kernels) on one QP solve in 60: that QP fails with status ``error:<its type>``, the SQP
    handles it like any failed QP (a rejected step, the cold retry, the fallback), and no
    solve of the run is left failed by it."""
    def raises(solve):
        raise np.linalg.LinAlgError("injected")

    trainer = _train_with_faults(monkeypatch, RiccatiBackend, 60, raises)
    assert sum(r.solve_failures for r in trainer.records) == 0


def test_a_solve_whose_qps_all_raise_reports_the_error_as_its_status(monkeypatch):
    import torchship as ts

    def boom(self, *args, **kwargs):
        raise ZeroDivisionError("injected")

    monkeypatch.setattr(RiccatiBackend, "solve", boom)
    mpc = ts.ScenarioTreeMPC.paper(ts.Mission.paper(0), horizon=6, fallback=None)
    theta_h = mpc.theta.theta_h
    theta_h.requires_grad_(True)
    with pytest.warns(ts.MPCSolveWarning):
        sol = mpc.value(torch.zeros(6, dtype=torch.float64))
    assert sol.status == "qp_failed:error:ZeroDivisionError"
    assert not sol.value.requires_grad  # no gradient from a failed solve


def test_a_diverging_plant_stops_the_run_with_its_message_and_resume_picks_up(tmp_path, monkeypatch):
    out, cfg = tmp_path / "run", validate_config({**TINY, "missions": 3})
    real, real_step, calls = CyberShip2.plant_step_np, ShipEnv.step, [0]
    steps_per_mission = int(round(cfg.mission.time_limit / 0.5))

    def step(self, action):  # the plant's own steps (its Jacobians integrate it too), counted
        calls[0] += 1
        return real_step(self, action)

    def nan_in_mission_2(self, *args, **kwargs):
        s = real(self, *args, **kwargs)
        return np.full_like(s, np.nan) if calls[0] == steps_per_mission + 3 else s

    monkeypatch.setattr(ShipEnv, "step", step)
    monkeypatch.setattr(CyberShip2, "plant_step_np", nan_in_mission_2)
    with pytest.raises(RuntimeError, match="the plant diverged"):
        run_experiment(cfg, out, progress=False, figures=False)
    folder = RunFolder(out)
    assert [p.name for p in sorted(folder.checkpoints.glob("*"))] == ["mission_001.pt"]  # mission 1 kept
    saved = folder.load_checkpoint(folder.latest_checkpoint())
    assert all(bool(torch.isfinite(v).all()) for v in saved["theta"].values())

    monkeypatch.undo()
    said: list[str] = []
    summary = run_experiment(cfg, out, resume=True, progress=False, figures=False, log=said.append)
    assert said == [f"resuming {out}: training mission 2 of 3 (1 done), then the evaluation"]
    assert summary["missions"] == 3 and all(np.isfinite(summary["mission_costs"]))

    # the last checkpoint cut short: passed over with a message, mission 3 runs again to the same bits
    last = folder.checkpoint_path(3)
    last.write_bytes(last.read_bytes()[: last.stat().st_size // 2])
    folder.summary.unlink()
    said.clear()
    again = run_experiment(cfg, out, resume=True, progress=False, figures=False, log=said.append)
    assert said[0].startswith(f"{last} is unreadable (") and said[0].endswith("): passed over")
    assert said[1] == f"resuming {out}: training mission 3 of 3 (2 done), then the evaluation"
    assert again["mission_costs"] == summary["mission_costs"]
    assert folder.load_checkpoint(last)["format"] == saved["format"]  # written anew, whole
    assert json.loads(folder.summary.read_text())["missions"] == 3
