"""The objects a configuration describes: the missions, the learning MPC, the optimiser and
its schedule, the learner, the exploration and the trainer.

:mod:`trainers.schema` says what a configuration may hold, :mod:`trainers.config` checks it; this module turns a
checked one into the run's objects.  Every random stream (the missions' currents and winds,
the exploration noise, the LSTD and SPSA learners' generators) is its own spawn of the
configuration's ``seed``, so changing one part of a run leaves the others' draws alone.  The
builders take the checked :class:`~trainers.schema.Config` (:func:`~trainers.config.validate_config`).
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from torchship.environment import Mission
from torchship.mpc import ScenarioTreeMPC, SQPSettings
from torchship.mpc.backends.riccati import RiccatiSettings
from torchship.rl import (
    DPGUpdate,
    Exploration,
    GaussianExploration,
    Learner,
    LstdQLearningUpdate,
    NoExploration,
    OrnsteinUhlenbeckExploration,
    PathwiseUpdate,
    QLearningUpdate,
    SPSAUpdate,
    StateCritic,
)
from trainers.config import NUM_SCENARIOS, Config, ConfigError, default_config
from trainers.trainer import Trainer

__all__ = [
    "mission_seeds", "build_missions", "build_mpc", "experiment_mpc", "build_optimizer", "build_scheduler",
    "build_update", "build_exploration", "build_trainer",
]


def mission_seeds(seed: int, n_train: int, n_eval: int) -> tuple[list[int], list[int]]:
    """Training and evaluation mission seeds from one seed: two independent streams (a
    SeedSequence spawn), each prefix-stable (more missions keep the first ones); evaluation seeds
    never repeat a training seed."""
    train_ss, eval_ss = np.random.SeedSequence(seed).spawn(2)
    train = [int(x) for x in train_ss.generate_state(n_train)]
    pool = [int(x) for x in eval_ss.generate_state(n_eval + n_train)]
    evals = [x for x in pool if x not in set(train)][:n_eval]
    return train, evals


def exploration_seed(seed: int) -> int:
    return int(np.random.SeedSequence(seed).spawn(3)[2].generate_state(1)[0])


def build_missions(cfg: Config) -> tuple[list[Mission], list[Mission]]:
    """(training missions, evaluation missions): ``Mission.paper(seed_i, **cfg.mission)``."""
    train, evals = mission_seeds(cfg.seed, cfg.missions, cfg.evaluation.missions)
    options = cfg.mission.model_dump()
    return [Mission.paper(s, **options) for s in train], [Mission.paper(s, **options) for s in evals]


def build_mpc(cfg: Config, mission: Mission) -> ScenarioTreeMPC:
    """The learning MPC of a configuration on ``mission``: ``ScenarioTreeMPC.paper``'s problem
    with the configuration's theta, horizon and solver settings."""
    m, th = cfg.mpc, cfg.theta
    plain = ("learn", "terminal_smoothing")  # not tensors
    theta_kwargs = {k: torch.tensor(v, dtype=torch.float64) for k, v in th if k not in plain}
    theta_kwargs["terminal_smoothing"] = th.terminal_smoothing
    theta_kwargs["learn"] = tuple(th.learn)
    sqp = SQPSettings(kkt_tol=m.kkt_tol, max_iter=m.max_iter, stall_iter=m.stall_iter)
    riccati = RiccatiSettings(**m.riccati.model_dump()) if m.solver == "riccati" else None
    return ScenarioTreeMPC.paper(mission, horizon=m.horizon, solver=m.solver, qp_tol=m.qp_tol, sqp=sqp,
                                 restart_progress=m.restart_progress, theta_kwargs=theta_kwargs,
                                 fallback=None if m.fallback == "none" else m.fallback, riccati=riccati)


def experiment_mpc(mission: Mission) -> ScenarioTreeMPC:
    """The MPC ``torchship-train`` starts learning from, by default, on ``mission``.

    The paper's problem (:meth:`ScenarioTreeMPC.paper <torchship.mpc.ScenarioTreeMPC.paper>`:
    N = 20, dt = 0.5, M = 3) with the experiment's theta and settings: the conservative start
    theta^h = 3, omega 100, the terminal distance term c = [10, 1, 1], kkt_tol 1e-5, the cold
    restart on no progress.  ``ScenarioTreeMPC.paper(mission)`` alone keeps the library's
    defaults (:class:`~torchship.mpc.MPCParameters`: theta^h 0.2, omega 1000, a quadratic
    terminal cost; :class:`~torchship.mpc.SQPSettings`: kkt_tol 1e-6).
    """
    return build_mpc(default_config(), mission)


def build_optimizer(cfg: Config, mpc: ScenarioTreeMPC) -> torch.optim.Optimizer:
    """The optimiser over the learnable parts of theta, one parameter group per part (named
    ``group["part"]``), each with its own learning rate when ``optimizer.lr`` is a mapping."""
    o = cfg.optimizer
    th = mpc.theta
    groups = []
    for part in th.PARTS:
        params = list(th.terminal_cost.parameters()) if part == "terminal" else [getattr(th, part)]
        params = [p for p in params if p.requires_grad]
        if params:
            lr = o.lr[part] if isinstance(o.lr, Mapping) else o.lr
            groups.append({"params": params, "lr": lr, "part": part})
    if not groups:
        raise ConfigError("theta.learn = []: nothing to learn (name at least one part)")
    if o.name == "sgd":
        return torch.optim.SGD(groups, lr=groups[0]["lr"], momentum=o.momentum)
    if o.name == "rmsprop":
        return torch.optim.RMSprop(groups, lr=groups[0]["lr"], momentum=o.momentum)
    return torch.optim.Adam(groups, lr=groups[0]["lr"], betas=tuple(o.betas))


@dataclass
class ScheduleFactor:
    """lr factor after k missions or updates: 1 (constant), gamma^k (exponential), gamma^(k //
    step_size) (step), the closed forms of torch's ``ExponentialLR`` and ``StepLR``.  A callable
    object, not a closure, so ``LambdaLR.state_dict`` keeps it."""

    kind: str
    gamma: float
    step_size: int

    def __call__(self, k: int) -> float:
        if self.kind == "exponential":
            return self.gamma ** k
        if self.kind == "step":
            return self.gamma ** (k // self.step_size)
        return 1.0


def build_scheduler(cfg: Config, optimizer: torch.optim.Optimizer) -> torch.optim.lr_scheduler.LambdaLR:
    """``optimizer.schedule`` as one ``LambdaLR`` with a factor per parameter group (its
    ``group["part"]``'s schedule); :class:`~trainers.trainer.Trainer` steps it per
    ``optimizer.schedule.every``."""
    sched = cfg.optimizer.schedule  # a checked table: its "parts" are keyed by theta's part names
    factors = []
    for group in optimizer.param_groups:
        spec = sched["parts"].get(group.get("part"), sched)
        factors.append(ScheduleFactor(spec["kind"], spec["gamma"], spec["step_size"]))
    return torch.optim.lr_scheduler.LambdaLR(optimizer, factors)


def lstd_seed(seed: int) -> int:
    """The LSTD learner's batch-sampling seed (its own SeedSequence stream)."""
    return int(np.random.SeedSequence(seed).spawn(4)[3].generate_state(1)[0])


def spsa_seed(seed: int) -> int:
    """The SPSA learner's sign generator's seed (its own SeedSequence stream)."""
    return int(np.random.SeedSequence(seed).spawn(5)[4].generate_state(1)[0])


def _coordinates_error(err: ValueError, argument: str, field: str, cfg: Config) -> ConfigError:
    """A learner's ValueError about ``argument['NAME']`` as the configuration's ``field.NAME``."""
    text = re.sub(rf"^{argument}\['([^']+)'\]", rf"{field}.\1", str(err))
    if not text.startswith(field):
        text = f"{field}: {text}"
    if "is not learned" in text:
        text += f" (theta.learn = {cfg.theta.learn})"
    return ConfigError(text)


def build_update(cfg: Config, optimizer: torch.optim.Optimizer, mpc: ScenarioTreeMPC) -> Learner:
    """The learner of ``trainer.method``: ``pathwise`` (:class:`~torchship.rl.PathwiseUpdate`
    with ``trainer.pathwise``), ``q`` (:class:`~torchship.rl.QLearningUpdate`), ``lstdq``
    (:class:`~torchship.rl.LstdQLearningUpdate` with ``trainer.lstd``), ``dpg``
    (:class:`~torchship.rl.DPGUpdate` with ``trainer.dpg``) or ``spsa``
    (:class:`~torchship.rl.SPSAUpdate` with ``trainer.spsa``)."""
    t, clip, params = cfg.trainer, cfg.optimizer.max_grad_norm, dict(mpc.theta.named_parameters())
    if t.method == "spsa":
        try:
            return SPSAUpdate(optimizer, params, t.spsa.perturbation, project=mpc.theta.project_,
                              seed=spsa_seed(cfg.seed), max_grad_norm=clip, decay=t.spsa.decay)
        except ValueError as err:
            raise _coordinates_error(err, "sizes", "trainer.spsa.perturbation", cfg) from None
    if t.method == "pathwise":
        w = t.pathwise
        critic = StateCritic(w.features, trace_decay=w.trace_decay, ridge=w.ridge, buffer_size=w.buffer_size)
        try:
            return PathwiseUpdate(optimizer, params, w.coordinates, critic=critic, project=mpc.theta.project_,
                                  max_grad_norm=clip)
        except ValueError as err:
            raise _coordinates_error(err, "coordinates", "trainer.pathwise.coordinates", cfg) from None
    common = dict(project=mpc.theta.project_, gamma=t.gamma)
    if t.method == "lstdq":
        return LstdQLearningUpdate(optimizer, seed=lstd_seed(cfg.seed), **common, **t.lstd.model_dump())
    if t.method == "dpg":
        d = t.dpg
        return DPGUpdate(optimizer, max_grad_norm=clip, ridge=d.ridge, trace_decay=d.trace_decay,
                         batch_episodes=d.batch_missions, batch_steps=d.batch_steps or None,
                         min_samples=d.min_samples, **common)
    return QLearningUpdate(optimizer, max_grad_norm=clip, **common)


def build_exploration(cfg: Config, mpc: ScenarioTreeMPC, dt: float) -> Exploration:
    """The noise of ``exploration.kind`` on the MPC's thrust bounds, with its own seed."""
    e = cfg.exploration
    lo, hi, seed = mpc.vessel.a_min, mpc.vessel.a_max, exploration_seed(cfg.seed)
    if e.kind == "none":
        return NoExploration(lo, hi, seed=seed)
    kw = dict(decay=e.decay, sigma_min=e.sigma_min, seed=seed)
    if e.kind == "ou":
        return OrnsteinUhlenbeckExploration(lo, hi, e.sigma, dt=dt, time_constant=e.time_constant, **kw)
    return GaussianExploration(lo, hi, e.sigma, **kw)


def build_trainer(cfg: Config, callbacks: Sequence[Any] = ()) -> tuple[Trainer, list[Mission]]:
    """The trainer on the configured training missions, and the evaluation missions."""
    train, evals = build_missions(cfg)
    mpc = build_mpc(cfg, train[0])
    t = cfg.trainer
    optimizer = build_optimizer(cfg, mpc)
    trainer = Trainer(
        mpc, train, optimizer, build_exploration(cfg, mpc, train[0].dt),
        update=build_update(cfg, optimizer, mpc), lr_scheduler=build_scheduler(cfg, optimizer),
        schedule_every=cfg.optimizer.schedule["every"],
        gamma=t.gamma, cost_scale=t.cost_scale,
        terminal_weight_scale=t.terminal_weight_scale,
        terminal_position_weights=np.broadcast_to(t.terminal_position_weights, (NUM_SCENARIOS,)).tolist(),
        observer=None if t.observer == "none" else t.observer, observer_gain=t.observer_gain,
        observe_in_learning=t.observe_in_learning, reuse_value_solve=t.reuse_value_solve,
        record_predictions=t.record_predictions, callbacks=callbacks,
        dpg_features=t.dpg.features, pathwise_window=t.pathwise.window,
    )
    return trainer, evals
