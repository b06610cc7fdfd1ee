"""scripts/sweep.py: the runs it plans, the table it builds from the runs' summaries, and its
Ray path against its serial one (the same summaries, bit for bit)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))

import sweep  # noqa: E402

from trainers.config import ConfigError, parse_override  # noqa: E402

TINY = {"missions": 1, "mission": {"time_limit": 5.0}, "mpc": {"horizon": 8}, "evaluation": {"missions": 2}}


def test_overrides_read_as_yaml():
    assert parse_override("optimizer.lr.theta_h=1e-3") == {"optimizer": {"lr": {"theta_h": 1e-3}}}
    assert parse_override("theta.theta_h=[0.5, 1]") == {"theta": {"theta_h": [0.5, 1]}}
    for bad in ("mpc.horizon", "=3", "a..b=1"):
        with pytest.raises(ConfigError):
            parse_override(bad)


def test_the_plan_has_every_run_with_its_overrides(tmp_path):
    (tmp_path / "tiny.yaml").write_text(yaml.safe_dump(TINY))
    runs = sweep.plan_runs(["default", str(tmp_path / "tiny.yaml")],
                           {"plain": [], "lr3": ["optimizer.lr.theta_h=1e-3"]}, [0, 2], ["evaluation.missions=3"])
    assert [(r.config, r.method, r.seed) for r in runs] == [
        (c, m, s) for c in ("default", "tiny") for m in ("plain", "lr3") for s in (0, 2)]
    by = {(r.config, r.method, r.seed): r.cfg for r in runs}
    assert by["tiny", "lr3", 2].optimizer.lr["theta_h"] == 1e-3 and by["tiny", "lr3", 2].mpc.horizon == 8
    assert by["default", "plain", 0].optimizer.lr["theta_h"] == 0.3
    assert all(c.evaluation.model_dump() == {"missions": 3, "workers": 1} for c in by.values())
    assert runs[0].folder(tmp_path) == tmp_path / "default" / "plain" / "seed_0"
    with pytest.raises(ConfigError, match="default/bad"):  # checked before anything runs
        sweep.plan_runs(["default"], {"bad": ["mpc.horizon=1"]}, [0])


def _summary(seed: int, ji, jl) -> dict:
    return {"improvement_eval": 1 - np.mean(jl) / np.mean(ji), "improvement_eval_median": None,
            "eval_seeds": [100 + seed, 200 + seed], "eval_cost_initial": ji, "eval_cost_final": jl,
            "eval_cost_initial_mean": float(np.mean(ji)), "eval_cost_final_mean": float(np.mean(jl)),
            "collisions": 0, "eval_collisions": {"initial": 1, "final": 0}, "min_clearance": 1.1,
            "eval_min_clearance": {"initial": 0.4, "final": 0.9}, "solve_failures": 2, "eval_solve_failures": 0,
            "wall_time": {"train_s": 10.0, "eval_s": 5.0}, "mission_costs": [1.0], "theta_h_initial": 1.0}


def test_the_table_pools_the_seeds_and_reads_the_oracle():
    rows = [sweep.run_row(_summary(0, [100.0, 200.0], [90.0, 190.0]), 0),
            sweep.run_row(_summary(1, [100.0, 300.0], [100.0, 280.0]), 1)]
    def point(th, J, collisions=None):
        return {"theta_h": th, "c": 10, "J": J, "collisions_per_mission": collisions or [0] * len(J)}

    zero = {"theta_h": [1, 1], "c": 10}
    oracle = {"seeds": [{"seed": 0, "eval_seeds": [100, 200, 300], "J_0_per_mission": [100.0, 200.0, 50.0],
                         "theta_0": zero,
                         "points": [point([1, 1], [100.0, 200.0, 50.0]), point([0.5, 1], [80.0, 180.0, 10.0]),
                                    # cheaper, but it collides on the run's missions: not J*
                                    point([0.2, 1], [10.0, 10.0, 10.0], [0, 3, 0])]},
                        # seed 1's oracle saw another configuration: its J(theta_0) is not the run's
                        {"seed": 1, "eval_seeds": [101, 201], "J_0_per_mission": [100.0, 301.0], "theta_0": zero,
                         "points": [point([1, 1], [100.0, 301.0])]}]}
    e = sweep.aggregate(rows, [oracle])
    assert e["improvement_eval_mean"] == pytest.approx(np.mean([1 - 140 / 150, 1 - 190 / 200]))
    assert e["gap_closed"][0]["gap_closed"] == pytest.approx((150 - 140) / (150 - 130))  # J* on the run's 2 missions
    assert e["gap_closed"][1]["gap_closed"] is None and e["gap_closed_mean"] == pytest.approx(0.5)
    assert e["collisions"] == {"training": 0, "eval_initial": 2, "eval_learned": 0}
    assert e["min_clearance"] == 0.4 and e["failed_solves"] == {"training": 4, "evaluation": 0}
    assert e["ci95_missions"] == sweep.aggregate(rows)["ci95_missions"]  # seeded
    assert e["wall_s_per_run"] == 15.0
    text = sweep.markdown_table({"default / q": e})
    assert text.count("\n") == 2 and "0.50 (0.50, n/a)" in text


@pytest.mark.slow
def test_the_ray_path_gives_the_serial_paths_summaries(tmp_path):
    """Two seeds of a tiny configuration, serially in this process and as Ray tasks: the same
    summary.json but for the machine's measurements; a second sweep only reads them."""
    import ray  # noqa: F401 - the test extra has it: a missing ray fails here, it does not skip
    (tmp_path / "tiny.yaml").write_text(yaml.safe_dump(TINY))
    common = ["--seeds", "0", "1", "--configs", str(tmp_path / "tiny.yaml")]
    assert sweep.main(["--out", str(tmp_path / "serial"), "--serial", *common]) == 0
    assert sweep.main(["--out", str(tmp_path / "ray"), "--num-cpus", "2", *common]) == 0

    def summary(out: str, seed: int) -> dict:
        s = json.loads((tmp_path / out / "tiny" / "default" / f"seed_{seed}" / "summary.json").read_text())
        return {k: v for k, v in s.items() if k not in ("wall_time", "resources")}

    for seed in (0, 1):
        assert summary("serial", seed) == summary("ray", seed)
    tables = [json.loads((tmp_path / out / "sweep.json").read_text())["table"]["tiny / default"]
              for out in ("serial", "ray")]
    for t in tables:
        t.pop("wall_s_per_run"), t.pop("wall_s_total")
    assert tables[0] == tables[1]
    assert (tmp_path / "ray" / "learning_curves.png").exists() and (tmp_path / "ray" / "paired_differences.png").exists()
    before = (tmp_path / "serial" / "tiny" / "default" / "seed_0" / "summary.json").stat().st_mtime_ns
    assert sweep.main(["--out", str(tmp_path / "serial"), "--serial", *common]) == 0
    assert (tmp_path / "serial" / "tiny" / "default" / "seed_0" / "summary.json").stat().st_mtime_ns == before
