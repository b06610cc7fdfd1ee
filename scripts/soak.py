"""A soak of the experiment's loops: memory, failed solves and time per mission over many missions.

Two parts, each in this one process:

* evaluation-style missions (learning and exploration off, the configuration's initial theta)
  one after the other on the run's evaluation missions and more of their stream: the resident
  memory after each, its failed solves, its wall time;
* learning missions of ``torchship-train``'s run, resumed every ``--resume-every`` missions
  (each chunk a ``--resume`` of the run folder with more missions, as after Ctrl-C): the
  memory after each mission, the failed solves and wall time per chunk.

It prints one JSON object; ``rss_flat`` compares the memory after the first ``--settle``
missions with the largest later value (a leak grows it mission by mission).  Before the
evaluation's first mission the IPOPT fallback's two solvers are built (one cold and one warm
solve), as a process holds them after its first fallbacks: the MPC builds them on first use,
some tens of missions in, and that one step of ~20 MB is not growth (``--no-prebuild`` measures
it; each row's ``fallback_solvers_built`` says when it came).

    python scripts/soak.py [--config FILE] [--eval-missions 200] [--learn-missions 50]
                           [--resume-every 10] [--out runs/soak] [--json soak.json]
    python scripts/soak.py --config configs/quick.yaml --eval-missions 6 --learn-missions 4 --resume-every 2

(the last: a short version, well under a minute here)
"""

from __future__ import annotations

import argparse
import shutil
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from torchship.environment import Mission
from torchship.mpc.ipopt import IpoptNLP, theta_vector
from torchship.mpc.policy import IpoptFallback
from trainers.build import build_trainer, mission_seeds
from trainers.callbacks import current_rss_mb
from trainers.config import Config, deep_merge, load_config, validate_config
from trainers.run import run_experiment
from trainers.trainer import Trainer

from _report import emit_json  # scripts/ is on sys.path when a script runs


def flatness(rss: Sequence[float | None], settle: int) -> dict[str, Any] | None:
    """The memory after the first ``settle`` missions against the largest later value."""
    values = [r for r in rss if r is not None]
    if len(values) <= settle:
        return None
    base, top = values[settle - 1], max(values[settle:])
    return {"after_settle_mb": base, "max_later_mb": top, "growth": top / base - 1.0}


def build_solvers(nlp: IpoptNLP, trainer: Trainer, mission: Mission) -> None:
    """Both of the fallback NLP's solvers built (a cold solve at the mission's start, a warm one
    from it): what a process holds after its first fallbacks."""
    theta, s = theta_vector(trainer.mpc.theta), mission.start.numpy()
    nlp.solve(s, theta, warm=nlp.solve(s, theta))


def soak_evaluation(cfg: Config, missions: int, prebuild: bool) -> dict[str, Any]:
    """``missions`` evaluation-style missions in this process, one after the other."""
    trainer, _ = build_trainer(cfg)
    # the run's evaluation missions, continued in their own stream of seeds
    seeds = mission_seeds(cfg.seed, cfg.missions, missions)[1]
    fallback = IpoptFallback.nlp(trainer.mpc.nlp, trainer.mpc.theta.terminal_cost)
    if prebuild:
        build_solvers(fallback, trainer, Mission.paper(seeds[0], **cfg.mission.model_dump()))
    rows = []
    for seed in seeds:
        t0 = time.perf_counter()
        (rec,) = trainer.evaluate([Mission.paper(seed, **cfg.mission.model_dump())])
        rows.append({"seed": seed, "J": rec.cost, "steps": rec.num_steps, "failed_solves": rec.solve_failures,
                     "wall_s": time.perf_counter() - t0, "rss_mb": current_rss_mb(),
                     "fallback_solvers_built": fallback.solvers_built})
    return {"missions": rows, "failed_solves": sum(r["failed_solves"] for r in rows),
            "fallback_prebuilt": prebuild}


def soak_learning(cfg: Config, missions: int, every: int, out: Path) -> dict[str, Any]:
    """A run of ``missions`` learning missions, resumed every ``every`` missions."""
    if out.exists():
        shutil.rmtree(out)
    chunks = []
    for done in range(0, missions, every):
        n = min(done + every, missions)
        t0 = time.perf_counter()
        summary = run_experiment(deep_merge(cfg, {"missions": n, "evaluation": {"missions": 0}}), out,
                                 resume=done > 0, progress=False, figures=False)
        chunks.append({"missions": n, "wall_s": time.perf_counter() - t0, "failed_solves": summary["solve_failures"]})
    rss = {str(k): v for k, v in summary["resources"]["rss_mb_after_mission"].items()}  # keys as in its JSON
    return {"chunks": chunks, "rss_mb_after_mission": rss,
            "wall_s_per_mission": summary["wall_time"]["train_per_mission_s"],
            "failed_solves": summary["solve_failures"], "mission_costs": summary["mission_costs"]}


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", type=Path, help="configuration over the defaults (default: the paper's)")
    ap.add_argument("--eval-missions", type=int, default=200)
    ap.add_argument("--learn-missions", type=int, default=50)
    ap.add_argument("--resume-every", type=int, default=10)
    ap.add_argument("--settle", type=int, default=10, help="missions before the memory is expected flat")
    ap.add_argument("--out", type=Path, default=Path("runs/soak"), help="the learning part's run folder")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--no-prebuild", action="store_true",
                    help="build the IPOPT fallback's solvers on first use, not before the evaluation's first mission")
    args = ap.parse_args(argv)
    cfg = load_config(args.config) if args.config else validate_config()
    result: dict[str, Any] = {"config": str(args.config or "default")}
    if args.eval_missions > 0:
        ev = soak_evaluation(cfg, args.eval_missions, prebuild=not args.no_prebuild)
        ev["rss_flat"] = flatness([r["rss_mb"] for r in ev["missions"]], min(args.settle, args.eval_missions))
        result["evaluation"] = ev
    if args.learn_missions > 0:
        learn = soak_learning(cfg, args.learn_missions, max(args.resume_every, 1), args.out)
        rss = [learn["rss_mb_after_mission"].get(str(k + 1)) for k in range(args.learn_missions)]
        learn["rss_flat"] = flatness(rss, min(args.settle, args.learn_missions))
        result["learning"] = learn
    emit_json(result, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
