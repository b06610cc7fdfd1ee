r"""The experiment's configuration: defaults (the paper's experiment), validation, files, and
the objects it builds (missions, MPC, optimiser, exploration, trainer).

A configuration is a plain nested dict (sections of scalars and lists), read from TOML or YAML
(by suffix) and merged over :func:`default_config`; every value is checked and a bad one raises
:class:`ConfigError` naming the field and its allowed range, e.g.
``optimizer.lr = -1.0: must be a number > 0``.

The default is the paper's experiment (Section "Simulation"): 7 missions of
``Mission.paper(seed_i)`` (same start, target and obstacles; a new random current map and wind
per mission, the seeds drawn from ``seed``), the scenario-tree RMPC with N = 20, M = 3, and
Q-learning of theta^h (the tightening, starting conservative, the paper's Fig. "result4.5")
and Theta^V (the terminal cost's weights); the stage weights Theta^l stay fixed (see below).

Choices the paper leaves open, and why (measured on the paper's missions, N = 20):

- ``theta.theta_h = 1.0``: every tightened obstacle is the inflated ellipse scaled by
  sqrt(2), i.e. 1.1-1.7 m of extra clearance on the ellipses' axes (see
  :func:`tightening_clearance`; the danger zone of L, h + d > 0 with d = 0.3, is 0.4-0.6 m).
  RL is left to reduce it.
- Costs: the time-to-go is in the terminal cost.  L prices time (20 per step) and energy, so
  its cost-to-go is about proportional to the distance left; the MPC's value is compared with
  it step by step in the TD error.  With quadratic position costs (1e-2 per stage, 1e-1
  terminal: the defaults until commit 53299bb, ``configs/quadratic_costs.yaml``) V dropped by
  ~w d per step, far more far from the target than near it: the median TD error was -11.9 at
  35-50 m from the target and +1.1 at 5-15 m, and 0.29 of theta^h's net decrease of 0.30 over
  a run came from steps more than 2.5 m from any obstacle (seed 0 at 1c72265;
  ``scripts/run_stats.py``).  Now V^f has the norm term c (sqrt(|p - p_ref|^2 + 1) - 1),
  c = 10 per metre (the paper's "weighted vector norm" on the position), the quadratic
  position weights are 1e-3 per stage and 1e-2 terminal: V drops by ~c times the progress of
  x_N, about constant (median TD error -1.2..+1.0 in every distance band of the README's five
  runs).  The initial theta's closed loop got
  better too (``scripts/evaluate_theta.py``, see the README).
- The failure scenarios' (k = 2, 3) state and terminal weights are 0.1 of the nominal ones.
  With equal weights the shared first input hedges against a thruster dying *in this step* so
  much that the closed loop crawled at ~0.4 m/s (no arrival in 240 s).  Their thrust weighs as
  much as the nominal scenario's: at 0.1 of it their late bow-thruster inputs were nearly
  free, and the Lagrangian's negative curvature made the QP steps jump them from bound to
  bound (traced with ad hoc instrumentation of the SQP); ``scripts/replay_solves.py`` on four
  recorded training segments (1188 solves): 221 -> 146 failed solves.
- ``theta.learn = [theta_h, terminal]``, ``optimizer.lr`` theta^h 1e-4, terminal 1e-4 (one
  parameter group per part, clipped separately at ``max_grad_norm = 50``: a step moves a part
  by <= 5e-3).  The stage weights are not learned: the gradient of Q w.r.t. a stage position
  weight is a sum of squared distances (~1e4 m^2), and learning them (seed 0, all three parts)
  took the north weight 0.001 -> 0.006 and the east one to 0 in 7 missions, a quadratic shape
  back in V.  Learning them is one ``theta.learn`` entry away.
- ``trainer.cost_scale = 0.2``: kappa converts L (W per step) into the MPC's cost units.  At
  kappa = 0.15 (a seed-0 run learning all three parts, no evaluation; ``scripts/run_stats.py``
  on it) the median TD error of the applied updates was -1.0, and -0.4..-1.4 in every band
  of distance to the target, i.e. kappa L fell short of V's drop by about 1 in 25; 0.2 closes
  that gap: in the README's five runs the median is -0.34..-0.01 per run (kappa = 1 is the
  paper's literal rule).  A one-sided TD error walks theta^h
  down wherever a tightened constraint is active, whatever the obstacle clearance.
- ``trainer.terminal_position_weights = [3, 0.3, 0.3]``: the terminal controller's stage pull
  on the position (the learning MPC's 1e-3 is deliberately weak).  With 0.1 the current held
  the ship 1.5-3 m off the target, circling, until the time limit in one evaluation mission of
  seed 1 (ad hoc runs of that mission's terminal phase from four states of its trajectory,
  not a committed script: 1/4 arrivals in 60 s with 0.1, 3/4 with 1.0; of the two hardest
  states 1 with 1.0, both with 3.0); ``scripts/terminal_approach.py`` measures the approach
  from 35 near-target states.
- ``evaluation.missions = 8``: single evaluation missions change by +-50 % between two
  thetas a few percent apart (a stall behind an obstacle, a spin near the target), so with 4
  missions a run's ``improvement_eval`` moved from -0.2 % to +53 % (seed 1) and from +25 % to
  -5 % (seed 0) between two commits whose solver changes were small.
- ``mission.time_limit = 240`` s: the robust closed loop needs 44-67 s for the 41 m (the e483434
  campaign's 115 missions; 80-100 s before the MPC modelled the current), the rest is room.
- ``trainer.observer = "current"``, ``trainer.observer_gain = 0.3``: the terminal controller
  predicts with the estimated current (:class:`torchship.mpc.CurrentObserver`: the velocities
  relative to v_c_hat plus the drift v_c_hat dt, exact for a uniform current).  Without a model
  of the current it held the ship 1-3 m off the target in some missions until the time limit
  (mission 5 of seed 0: 480 steps, J = 10410 against ~3000-5000 for the others); with the
  additive d_hat (``"additive"``, the previous default) three evaluation missions of the
  8bc708e campaign whose target lies in a 0.25-0.3 m/s current still circled 2-4 m off it for
  175-362 steps; from the 16 hand-over states of that campaign's seed 3
  (``scripts/terminal_approach.py --run RUN``) the current model arrives 16/16 times in a
  median 21 steps, d_hat 14/16 (two circled until the time limit).
- ``trainer.observe_in_learning = true``: the learning MPC predicts with the estimated current
  too (in the learning phase and the evaluation).  The paper's RMPC meets the unknown current
  by tightening alone; here that left the ship drifting into obstacles while the SQP failed in
  clusters, and stalled near obstacle 1: collisions in 4 of the 5 seeds of the 0eb09d7
  campaign (min clearance -2.4 m, 5 of 80 evaluation missions with stalls of 30+ slow steps),
  none with the current model (e483434; min clearance 0.86 m, mean evaluation J of the initial
  theta 3349 -> 2703).
- ``theta.omega = theta.omega_f = 100`` (the slacks' weight per unit of h and stage; the
  library default is 1000).  Where a tightened constraint cannot be met (the ship already
  inside the tightened ellipse, a failure scenario that cannot turn away) the slacks are active
  and their multipliers equal omega; at 1000 the SQP failed in clusters there (e.g. 20 of the
  21 V solves of steps 82-102 of seed 2's first training mission, near obstacle 2).
  ``scripts/replay_solves.py`` on three recorded training segments (seed 2 missions 1 and 6,
  seed 4 mission 1 of the 0dd0fb5 campaign, 150 steps each, 728 V and Q solves at the
  initial theta; ``--config`` with omega 100): 153 -> 97 failed solves (79 -> 51, 64 -> 45,
  10 -> 1) and 15-26 % fewer SQP iterations.  100 per unit of h is still far above the
  obstacle term of kappa L (kappa c = 0.2 * 200 = 40 per unit of h + d).
- ``optimizer.max_grad_norm = 50``: when a slack is active its multiplier is omega and
  grad Q w.r.t. theta^h is omega times the active stages (~1e3..1e4); clipping bounds one step
  to lr * 50 = 0.005.
- ``mpc.kkt_tol = 1e-5``, ``mpc.max_iter = 50``: most failed solves stalled with a KKT
  residual of 1e-6..1e-5; converged solves take a median 7 SQP iterations (99 % < 65).
- ``mpc.restart_progress = 1.0`` (m; null: off): a warm-started V solve whose plan gets less
  than 1 m closer to the target in the 10 s horizon is also solved cold, the lower optimum
  kept (``ScenarioTreeMPC(restart_progress=...)``).  Found in seed 2's evaluation mission 8
  (8bc708e/0eb09d7): the ship, turned away from the target west of obstacle 1, sat with its
  mains off for 174 steps drifting with the current while each warm start returned the same
  stalled plan; replayed from step 25, 60 steps took it from 31.9 to 29.2 m off the target,
  with the restart (taken once) to 17.7 m.
"""

from __future__ import annotations

import copy
import math
import numbers
import sys
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml

from torchship.environment import Mission
from torchship.mpc import ScenarioTreeMPC, SCPSettings
from torchship.rl import GaussianExploration, NoExploration, OrnsteinUhlenbeckExploration
from trainers.trainer import QLearningTrainer

__all__ = [
    "ConfigError", "default_config", "validate_config", "load_config", "dump_config", "mission_seeds",
    "build_missions", "build_mpc", "build_optimizer", "build_exploration", "build_trainer", "tightening_clearance",
    "read_config_file", "deep_merge",
]

NUM_SCENARIOS = 3  # the paper's tree: nominal, f2 dead, f3 dead
NUM_OBSTACLES = 2
_FAILURE_DIVISOR = 10.0  # the failure scenarios' cost weights are the nominal ones / 10


def _per_scenario(nominal: Sequence[float]) -> list[list[float]]:
    return [list(nominal)] + [[w / _FAILURE_DIVISOR for w in nominal] for _ in range(NUM_SCENARIOS - 1)]


def default_config() -> dict[str, Any]:
    """Every default (the paper's experiment; see the module docstring for the reasons)."""
    return {
        "seed": 0,
        "missions": 7,
        "mission": {"time_limit": 240.0, "substeps": 10, "target_radius": 1.0, "time_penalty": 20.0,
                    "danger_distance": 0.3},
        "mpc": {"horizon": 20, "solver": "piqp", "qp_tol": 1e-9, "kkt_tol": 1e-5, "max_iter": 50,
                "restart_progress": 1.0},
        "theta": {
            "theta_h": 1.0,
            "state_weights": _per_scenario([1e-3, 1e-3, 0.0, 1e-4, 1e-4, 1e-4]),
            "input_weights": [[1e-2, 1e-2, 1e-2] for _ in range(NUM_SCENARIOS)],  # not / 10: see above
            "terminal_weights": _per_scenario([1e-2, 1e-2, 0.0, 1e-2, 1e-2, 1e-2]),
            "terminal_distance_weights": [10.0, 1.0, 1.0],
            "terminal_smoothing": 1.0,
            "omega": 100.0,
            "omega_f": 100.0,
            "learn": ["theta_h", "terminal"],
        },
        "optimizer": {"name": "sgd", "lr": {"theta_h": 1e-4, "state_weights": 1e-5, "terminal": 1e-4},
                      "momentum": 0.0, "max_grad_norm": 50.0},
        "exploration": {"kind": "gaussian", "sigma": [0.1, 0.3, 0.3], "decay": 0.9995, "sigma_min": 0.0,
                        "time_constant": 2.0},
        "trainer": {"gamma": 1.0, "cost_scale": 0.2, "terminal_weight_scale": 10.0,
                    "terminal_position_weights": [3.0, 0.3, 0.3], "observer": "current", "observer_gain": 0.3,
                    "observe_in_learning": True, "reuse_value_solve": True,
                    "record_predictions": True},
        "evaluation": {"missions": 8, "workers": 2},
    }


# ---------------------------------------------------------------------- validation
class ConfigError(ValueError):
    """A configuration value is missing, unknown or out of range (the message names it)."""


Checker = Callable[[str, Any], Any]


def _fail(path: str, value: Any, want: str) -> ConfigError:
    return ConfigError(f"{path} = {value!r}: must be {want}")


def _real(low: float | None = None, high: float | None = None, strict: bool = False) -> Checker:
    parts = []
    if low is not None:
        parts.append(f"{'>' if strict else '>='} {low:g}")
    if high is not None:
        parts.append(f"<= {high:g}")
    want = "a number" + (" " + " and ".join(parts) if parts else "")

    def check(path: str, v: Any) -> float:
        if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(float(v)):
            raise _fail(path, v, want)
        x = float(v)
        if low is not None and (x <= low if strict else x < low) or high is not None and x > high:
            raise _fail(path, v, want)
        return x

    return check


def _integer(low: int, high: int | None = None) -> Checker:
    want = f"an integer >= {low}" + (f" and <= {high}" if high is not None else "")

    def check(path: str, v: Any) -> int:
        if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < low or (high is not None and v > high):
            raise _fail(path, v, want)
        return int(v)

    return check


def _optional(inner: Checker, want: str) -> Checker:
    def check(path: str, v: Any) -> Any:
        if v is None:
            return None
        try:
            return inner(path, v)
        except ConfigError:
            raise _fail(path, v, f"{want} or null (off)") from None

    return check


def _hint(inner: Checker, hint: str) -> Checker:
    """``inner`` with ``hint`` added to its error (e.g. where an older meaning of a value went)."""
    def check(path: str, v: Any) -> Any:
        try:
            return inner(path, v)
        except ConfigError as err:
            raise ConfigError(f"{err} ({hint})") from None

    return check


def _boolean(path: str, v: Any) -> bool:
    if not isinstance(v, bool):
        raise _fail(path, v, "true or false")
    return v


def _choice(*options: str) -> Checker:
    def check(path: str, v: Any) -> str:
        if v not in options:
            raise _fail(path, v, f"one of {list(options)}")
        return v

    return check


def _weights(n: int, low: float, strict: bool = False, per_scenario: bool = True) -> Checker:
    """A number, n numbers, or (``per_scenario``) NUM_SCENARIOS rows of n numbers, each >= low (> low)."""
    bound = f"{'>' if strict else '>='} {low:g}"
    rows = f" or {NUM_SCENARIOS} lists of {n} numbers (one per scenario)" if per_scenario else ""
    want = f"a number or a list of {n} numbers{rows}, each {bound}"
    shapes = ((), (n,), (NUM_SCENARIOS, n)) if per_scenario else ((), (n,))

    def check(path: str, v: Any) -> Any:
        try:
            a = np.asarray(v, dtype=float)
        except (TypeError, ValueError):
            raise _fail(path, v, want) from None
        if isinstance(v, bool) or a.shape not in shapes or not np.isfinite(a).all():
            raise _fail(path, v, want)
        if (a <= low).any() if strict else (a < low).any():
            raise _fail(path, v, want)
        return a.tolist()

    return check


def _learning_rate(path: str, v: Any) -> float | dict[str, float]:
    """A number > 0 for every learned part, or a mapping part -> number > 0."""
    from torchship.mpc import MPCParameters

    positive = _real(0.0, strict=True)
    if not isinstance(v, Mapping):
        try:
            return positive(path, v)
        except ConfigError:
            raise _fail(path, v, f"a number > 0 or a mapping from parts of {list(MPCParameters.PARTS)} to numbers > 0") from None
    unknown = sorted(set(v) - set(MPCParameters.PARTS))
    if unknown:
        raise ConfigError(f"{path}: unknown part(s) {unknown}; choose from {list(MPCParameters.PARTS)}")
    return {k: positive(f"{path}.{k}", x) for k, x in v.items()}


def _learn(path: str, v: Any) -> list[str]:
    from torchship.mpc import MPCParameters

    parts = MPCParameters.PARTS
    if isinstance(v, str) or not isinstance(v, Sequence) or any(p not in parts for p in v) or len(set(v)) != len(v):
        raise _fail(path, v, f"a list of distinct names from {list(parts)}")
    return list(v)


_SCHEMA: dict[str, Any] = {
    "seed": _integer(0, 2**32 - 1),
    "missions": _integer(1),
    "mission": {
        "time_limit": _real(0.5),
        "substeps": _integer(1),
        "target_radius": _real(0.0, strict=True),
        "time_penalty": _real(0.0),
        "danger_distance": _real(0.0),
    },
    "mpc": {
        "horizon": _integer(2),
        "solver": _choice("piqp", "clarabel"),
        "qp_tol": _real(0.0, 1e-3, strict=True),
        "kkt_tol": _real(0.0, 0.1, strict=True),
        "max_iter": _integer(1),
        "restart_progress": _optional(_real(0.0, strict=True), "a number > 0 (metres)"),
    },
    "theta": {
        "theta_h": _weights(NUM_OBSTACLES, 0.0),
        "state_weights": _weights(6, 0.0),
        "input_weights": _weights(3, 0.0, strict=True),
        "terminal_weights": _weights(6, 0.0),
        "terminal_distance_weights": _weights(NUM_SCENARIOS, 0.0, per_scenario=False),
        "terminal_smoothing": _real(0.0, strict=True),
        "omega": _weights(NUM_OBSTACLES, 0.0, strict=True, per_scenario=False),
        "omega_f": _weights(NUM_OBSTACLES, 0.0, strict=True, per_scenario=False),
        "learn": _learn,
    },
    "optimizer": {
        "name": _choice("sgd", "adam", "rmsprop"),
        "lr": _learning_rate,
        "momentum": _real(0.0, 1.0),
        "max_grad_norm": _optional(_real(0.0, strict=True), "a number > 0"),
    },
    "exploration": {
        "kind": _choice("gaussian", "ou", "none"),
        "sigma": _weights(3, 0.0, per_scenario=False),
        "decay": _real(0.0, 1.0, strict=True),
        "sigma_min": _weights(3, 0.0, per_scenario=False),
        "time_constant": _real(0.0, strict=True),
    },
    "trainer": {
        "gamma": _real(0.0, 1.0, strict=True),
        "cost_scale": _real(0.0, strict=True),
        "terminal_weight_scale": _real(1.0),
        "terminal_position_weights": _weights(NUM_SCENARIOS, 0.0, per_scenario=False),
        "observer": _choice("current", "additive", "none"),
        "observer_gain": _hint(_real(0.0, 1.0, strict=True),
                               "null no longer turns the observer off: trainer.observer: none does"),
        "observe_in_learning": _boolean,
        "reuse_value_solve": _boolean,
        "record_predictions": _boolean,
    },
    "evaluation": {"missions": _integer(0), "workers": _integer(1)},
}


# fields of older configurations (run folders) and what took their place
_REPLACED = {
    "trainer.terminal_position_scale": "by trainer.terminal_position_weights (absolute weights) in commit f849492, "
    "together with new cost defaults; configs/quadratic_costs.yaml has the earlier costs",
}


def _validate(schema: Mapping[str, Any], raw: Mapping[str, Any], defaults: Mapping[str, Any], prefix: str) -> dict:
    if not isinstance(raw, Mapping):
        raise ConfigError(f"{prefix.rstrip('.') or 'config'} must be a table/mapping, got {type(raw).__name__}")
    unknown = sorted(set(raw) - set(schema))
    if unknown:
        hints = "".join(f"; {prefix + k} was replaced: {_REPLACED[prefix + k]}" for k in unknown if prefix + k in _REPLACED)
        raise ConfigError(f"unknown config field(s) {[prefix + k for k in unknown]}; allowed: "
                          f"{[prefix + k for k in schema]}{hints}")
    out = {}
    for key, check in schema.items():
        path = prefix + key
        value = raw.get(key, defaults[key])
        if isinstance(check, Mapping):
            out[key] = _validate(check, value, defaults[key], path + ".")
        else:
            out[key] = check(path, value)
    return out


def validate_config(raw: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """``raw`` merged over the defaults and checked; raises :class:`ConfigError` naming the field."""
    cfg = _validate(_SCHEMA, raw or {}, default_config(), "")
    lr, learn = cfg["optimizer"]["lr"], cfg["theta"]["learn"]
    if isinstance(lr, Mapping) and set(learn) - set(lr):
        raise ConfigError(f"optimizer.lr has no learning rate for the learned part(s) {sorted(set(learn) - set(lr))} "
                          f"(theta.learn = {learn})")
    ex = cfg["exploration"]
    if np.any(np.asarray(ex["sigma_min"]) > np.max(np.asarray(ex["sigma"]))):
        raise ConfigError(f"exploration.sigma_min = {ex['sigma_min']!r}: must be <= exploration.sigma")
    return cfg


def load_config(path: str | Path) -> dict[str, Any]:
    """Read a TOML (.toml) or YAML (.yaml/.yml) file and validate it."""
    return validate_config(read_config_file(path))


def read_config_file(path: str | Path) -> dict[str, Any]:
    """The raw (unvalidated, not merged over the defaults) table of a TOML or YAML file."""
    path = Path(path)
    text = path.read_text()
    suffix = path.suffix.lower()
    if suffix == ".toml":
        if sys.version_info >= (3, 11):
            import tomllib
        else:  # pragma: no cover
            import tomli as tomllib
        try:
            raw = tomllib.loads(text)
        except tomllib.TOMLDecodeError as err:
            raise ConfigError(f"{path}: invalid TOML: {err}") from None
    elif suffix in (".yaml", ".yml"):
        try:
            raw = yaml.safe_load(text) or {}
        except yaml.YAMLError as err:
            raise ConfigError(f"{path}: invalid YAML: {err}") from None
    else:
        raise ConfigError(f"{path}: config files must end in .toml, .yaml or .yml")
    return raw


def dump_config(cfg: Mapping[str, Any]) -> str:
    """YAML text of a configuration (valid input for ``--config``)."""
    class Dumper(yaml.SafeDumper):
        pass

    # tables in block style, lists (vectors, weight rows) inline
    Dumper.add_representer(list, lambda d, v: d.represent_sequence("tag:yaml.org,2002:seq", v, flow_style=True))
    header = "# torchship-train configuration (YAML; TOML with the same tables works too)\n"
    return header + yaml.dump(dict(cfg), Dumper=Dumper, sort_keys=False, default_flow_style=False, width=1000)


# ---------------------------------------------------------------------- building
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


def build_missions(cfg: Mapping[str, Any]) -> tuple[list[Mission], list[Mission]]:
    """(training missions, evaluation missions): ``Mission.paper(seed_i, **cfg["mission"])``."""
    train, evals = mission_seeds(cfg["seed"], cfg["missions"], cfg["evaluation"]["missions"])
    make = lambda s: Mission.paper(s, **cfg["mission"])  # noqa: E731
    return [make(s) for s in train], [make(s) for s in evals]


def build_mpc(cfg: Mapping[str, Any], mission: Mission) -> ScenarioTreeMPC:
    m, th = cfg["mpc"], cfg["theta"]
    plain = ("learn", "terminal_smoothing")  # not tensors
    theta_kwargs = {k: torch.tensor(v, dtype=torch.float64) for k, v in th.items() if k not in plain}
    theta_kwargs["terminal_smoothing"] = th["terminal_smoothing"]
    theta_kwargs["learn"] = tuple(th["learn"])
    scp = SCPSettings(kkt_tol=m["kkt_tol"], max_iter=m["max_iter"])
    return ScenarioTreeMPC.paper(mission, horizon=m["horizon"], solver=m["solver"], qp_tol=m["qp_tol"], scp=scp,
                                 restart_progress=m["restart_progress"], theta_kwargs=theta_kwargs)


def build_optimizer(cfg: Mapping[str, Any], mpc: ScenarioTreeMPC) -> torch.optim.Optimizer:
    """The optimiser over the learnable parts of theta, one parameter group per part (named
    ``group["part"]``), each with its own learning rate when ``optimizer.lr`` is a mapping."""
    o = cfg["optimizer"]
    th = mpc.theta
    groups = []
    for part in th.PARTS:
        params = list(th.terminal_cost.parameters()) if part == "terminal" else [getattr(th, part)]
        params = [p for p in params if p.requires_grad]
        if params:
            lr = o["lr"][part] if isinstance(o["lr"], Mapping) else o["lr"]
            groups.append({"params": params, "lr": lr, "part": part})
    if not groups:
        raise ConfigError("theta.learn = []: nothing to learn (name at least one part)")
    if o["name"] == "sgd":
        return torch.optim.SGD(groups, lr=groups[0]["lr"], momentum=o["momentum"])
    if o["name"] == "rmsprop":
        return torch.optim.RMSprop(groups, lr=groups[0]["lr"], momentum=o["momentum"])
    return torch.optim.Adam(groups, lr=groups[0]["lr"])


def build_exploration(cfg: Mapping[str, Any], mpc: ScenarioTreeMPC, dt: float):
    e = cfg["exploration"]
    lo, hi, seed = mpc.vessel.a_min, mpc.vessel.a_max, exploration_seed(cfg["seed"])
    if e["kind"] == "none":
        return NoExploration(lo, hi, seed=seed)
    kw = dict(decay=e["decay"], sigma_min=e["sigma_min"], seed=seed)
    if e["kind"] == "ou":
        return OrnsteinUhlenbeckExploration(lo, hi, e["sigma"], dt=dt, time_constant=e["time_constant"], **kw)
    return GaussianExploration(lo, hi, e["sigma"], **kw)


def build_trainer(cfg: Mapping[str, Any], callbacks: Sequence[Any] = ()) -> tuple[QLearningTrainer, list[Mission]]:
    """The trainer on the configured training missions, and the evaluation missions."""
    train, evals = build_missions(cfg)
    mpc = build_mpc(cfg, train[0])
    t = cfg["trainer"]
    trainer = QLearningTrainer(
        mpc, train, build_optimizer(cfg, mpc), build_exploration(cfg, mpc, train[0].dt),
        gamma=t["gamma"], cost_scale=t["cost_scale"], max_grad_norm=cfg["optimizer"]["max_grad_norm"],
        terminal_weight_scale=t["terminal_weight_scale"],
        terminal_position_weights=np.broadcast_to(t["terminal_position_weights"], (NUM_SCENARIOS,)).tolist(),
        observer=None if t["observer"] == "none" else t["observer"], observer_gain=t["observer_gain"],
        observe_in_learning=t["observe_in_learning"], reuse_value_solve=t["reuse_value_solve"],
        record_predictions=t["record_predictions"], callbacks=callbacks,
    )
    return trainer, evals


def tightening_clearance(mission: Mission, theta_h: Any) -> list[dict[str, float]]:
    """Extra clearance the tightening h + theta^h <= 0 keeps on each obstacle's axes (m).

    h + theta <= 0 is the inflated ellipse (radii r + r_o) scaled by sqrt(1 + theta), so on the
    axes the ship's circle stays (r + r_o)(sqrt(1 + theta) - 1) off the obstacle.  Uses the
    nominal scenario's theta^h (row 0 when per scenario).
    """
    th = np.broadcast_to(np.asarray(theta_h, dtype=float), (NUM_SCENARIOS, len(mission.obstacles)))[0]
    out = []
    for t, obs in zip(th, mission.obstacles):
        grow = math.sqrt(1.0 + t) - 1.0
        rx, ry = obs.inflated_radii.tolist()
        out.append({"theta_h": float(t), "north_axis": rx * grow, "east_axis": ry * grow})
    return out


def deep_merge(base: Mapping[str, Any], override: Mapping[str, Any]) -> dict[str, Any]:
    """A copy of ``base`` with ``override``'s entries (recursively for tables)."""
    out = copy.deepcopy(dict(base))
    for k, v in override.items():
        out[k] = deep_merge(out[k], v) if isinstance(v, Mapping) and isinstance(out.get(k), Mapping) else v
    return out
