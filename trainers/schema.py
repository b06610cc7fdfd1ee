r"""The configuration's schema: one pydantic model per section (:class:`MissionConfig`,
:class:`MPCConfig`, :class:`ThetaConfig`, ...) and :class:`Config`, the whole, holding every
field's type, range and default; each field's docstring is its description (``--print-config``'s
comments).  The field types (:func:`Real`, :func:`Integer`, :func:`Weights`, ...) carry what a
field must be (:class:`Want`) for the error messages of :mod:`trainers.config`, which reads,
merges, validates and prints configurations; here is only what a configuration may hold, so the
defaults and the reasons for them read in one place.

The default is the paper's experiment: 7 missions of ``Mission.paper(seed_i)`` (same start,
target, obstacles; a new current and wind each), the scenario-tree RMPC with N = 20, M = 3,
Q-learning of theta^h and the terminal cost's weights.  Why each value the paper leaves open
is what it is (measured on the paper's missions; the scripts named reproduce it):

- ``theta.theta_h = 3``: the paper's conservative start, "a fairly large distance from the
  obstacles": each tightened ellipse is the inflated one scaled by sqrt(1 + 3) = 2, 2.7-4.2 m of
  extra clearance on its axes (:func:`tightening_clearance`), and RL is to find the tightening.
  It costs: mean J 2897 on 16 evaluation missions of seeds 0 and 1 against 2760 at theta^h = 2
  and 2693 at 1 (``scripts/evaluate_theta.py``); ``configs/tuned.yaml`` starts at 1 and
  ``configs/rmpc.yaml`` is the paper's RMPC, which meets the current by tightening alone.
- Costs: L prices time (20 per step) and energy, so V^f carries the time-to-go as a norm
  term c (sqrt(|p - p_ref|^2 + 1) - 1), c = 10 per metre, with weak quadratic position weights
  (1e-3 stage, 1e-2 terminal): V then drops ~c per metre of progress everywhere.  Quadratic
  costs alone (``configs/quadratic_costs.yaml``) gave TD errors of -11.9 far from the target
  and +1.1 near it, and moved theta^h far from any obstacle (``scripts/run_stats.py``).
- Failure scenarios' state and terminal weights are 0.1 of the nominal ones (equal weights:
  the closed loop crawled at ~0.4 m/s); their thrust weights are not (at 0.1 the SQP jumped
  their inputs bound to bound: 221 -> 146 failed solves, ``scripts/replay_solves.py``).
- ``theta.learn = [theta_h, terminal]``, ``optimizer.lr = 1e-4`` each, ``max_grad_norm = 50``
  (a step moves a part by <= 5e-3; an active slack makes grad Q ~ omega x stages, 1e3..1e4).
  Stage weights are not learned: their gradient is a sum of squared distances (~1e4 m^2) and
  learning them put a quadratic shape back into V in 7 missions.
- ``trainer.cost_scale = 0.2`` (kappa: L in the MPC's cost units): at 0.15 the median TD error
  was -1.0 in every distance band; 0.2 centres it (-0.34..-0.01 per run).
- ``trainer.terminal_position_weights = [3, 0.3, 0.3]``: a decisive approach after the
  hand-over; with 0.1 the current held the ship 1.5-3 m off the target
  (``scripts/terminal_approach.py``).
- ``trainer.observer = current``, ``observer_gain = 0.3``, ``observe_in_learning = true``:
  the MPCs predict with the estimated uniform current; without it, or with the additive
  d_hat, ships circled 1-4 m off the target or drifted into obstacles (collisions in 4 of 5
  seeds, none with it).
- ``theta.omega = omega_f = 100``: at 1000 the SQP failed in clusters where slacks are active
  (153 -> 97 failed solves at 100, ``scripts/replay_solves.py``); still above kappa c = 40.
- ``mpc.kkt_tol = 1e-5``, ``max_iter = 50``: failed solves stalled at 1e-6..1e-5.
- ``mpc.solver = riccati``: the structured interior point converges the SQP at hard states
  where PIQP's far KKT points of the nonconvex QPs made it crawl (``scripts/hard_states.py``),
  at a third of PIQP's time per QP; ``mpc.stall_iter = 30``, ``mpc.fallback = ipopt``: an SQP
  whose residual has not fallen tenfold in 30 iterations hands the NLP to IPOPT (``python
  scripts/hard_states.py --stall-iter 15``: 49 of 376 hard-state solves handed over, 45 of
  which the SQP alone finishes; at 30, 17).
- ``mpc.restart_progress = 1`` m: a warm V solve whose plan gains < 1 m in the horizon is
  also solved cold (a ship sat 174 steps with its mains off on a stalled warm start).
- ``trainer.method = q``; with ``dpg`` (docs/design.md, "Policy gradient"): ``dpg.trace_decay
  = 1`` (w from the observed cost-to-go: with 0 it inherits the baseline's error), the
  baseline ``features = [value]`` (V_theta with a fitted factor ~1; distance and V_theta
  together are collinear within a mission), ``ridge = 1e-2`` (the failure scenarios' theta^h
  are barely excited), ``batch_missions = 2``.
- ``evaluation.missions = 16``: single missions change by +-50 % between nearby thetas; with 4
  a run's evaluated improvement moved by tens of percent between small solver changes, and 8
  gave paired 95 % intervals ~15 % wide.
- ``mission.time_limit = 240`` s: the robust closed loop needs 44-67 s for the 41 m.
"""

# no ``from __future__ import annotations``: the schema's field types are built by calls
# (``Real(ge=0.5)``), evaluated where the models are defined
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Annotated, Any, Literal

import numpy as np
import torch
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, model_validator
from pydantic_core import PydanticCustomError

from torchship.environment import Mission
from torchship.mpc import MPCParameters
from torchship.mpc.backends.riccati import RiccatiSettings
from torchship.mpc.parameters import Bound, tightening_scale
from torchship.rl.pathwise import CRITIC_FEATURES
from trainers.trainer import DPG_FEATURES

__all__ = [
    "Config", "MissionConfig", "RiccatiConfig", "MPCConfig", "ThetaConfig", "OptimizerConfig", "ExplorationConfig",
    "LstdConfig", "DPGConfig", "SPSAConfig", "PathwiseConfig", "TrainerConfig", "EvaluationConfig", "Want",
    "tightening_clearance", "NUM_SCENARIOS", "NUM_OBSTACLES", "SCHEDULE_KINDS", "SCHEDULE_UNITS",
]

NUM_SCENARIOS = 3  # the paper's tree: nominal, f2 dead, f3 dead
NUM_OBSTACLES = 2
_BOUNDS = MPCParameters.BOUNDS  # theta's ranges: one table, read by the schema too
_FAILURE_DIVISOR = 10.0  # the failure scenarios' cost weights are the nominal ones / 10


def _per_scenario(nominal: Sequence[float]) -> list[list[float]]:
    return [list(nominal)] + [[w / _FAILURE_DIVISOR for w in nominal] for _ in range(NUM_SCENARIOS - 1)]


# ---------------------------------------------------------------------- field types
@dataclass(frozen=True)
class Want:
    """What a field must be, for its error message (``hint``: e.g. where an older meaning went)."""

    text: str
    hint: str | None = None


def _bounds(ge: float | None = None, gt: float | None = None, le: float | None = None) -> str:
    parts = [f">= {ge:g}"] if ge is not None else [f"> {gt:g}"] if gt is not None else []
    return " and ".join(parts + ([f"<= {le:g}"] if le is not None else []))


def Real(ge: float | None = None, gt: float | None = None, le: float | None = None, *,
         unit: str = "", hint: str | None = None) -> Any:
    """A finite number (an int is fine) in the range."""
    want = " ".join(x for x in ("a number", _bounds(ge, gt, le), unit) if x)
    return Annotated[float, Field(ge=ge, gt=gt, le=le, allow_inf_nan=False), Want(want, hint)]


def OptionalReal(gt: float, *, unit: str = "") -> Any:
    want = " ".join(x for x in ("a number", _bounds(gt=gt), unit) if x) + " or null (off)"
    return Annotated[float | None, Field(gt=gt, allow_inf_nan=False), Want(want)]


def Integer(ge: int, le: int | None = None) -> Any:
    want = f"an integer >= {ge}" + (f" and <= {le}" if le is not None else "")
    return Annotated[int, Field(ge=ge, le=le), Want(want)]


def Choice(*options: str) -> Any:
    return Annotated[Literal[options], Want(f"one of {list(options)}")]  # type: ignore[valid-type]


Boolean = Annotated[bool, Want("true or false")]


def _invalid(want: str, value: Any, sub: str = "") -> PydanticCustomError:
    """An error of a composite field; ``sub``: the path below the field (e.g. ``.theta_h``)."""
    return PydanticCustomError("torchship", "must be {want}", {"want": want, "sub": sub, "value": _show(value)})


def _show(value: Any) -> str:
    """A value as the file wrote it (YAML's null, true, false)."""
    if value is None or isinstance(value, bool):
        return {None: "null", True: "true", False: "false"}[value]
    return repr(value)


def Weights(n: int, bound: Bound = Bound(0.0), per_scenario: bool = True) -> Any:
    """A number, n numbers, or (``per_scenario``) NUM_SCENARIOS rows of n numbers, each in ``bound``."""
    rows = f" or {NUM_SCENARIOS} lists of {n} numbers (one per scenario)" if per_scenario else ""
    want = f"a number or a list of {n} numbers{rows}, each {bound}"
    shapes = ((), (n,), (NUM_SCENARIOS, n)) if per_scenario else ((), (n,))

    def check(v: Any) -> Any:
        try:
            a = np.asarray(v, dtype=float)
        except (TypeError, ValueError):
            raise _invalid(want, v) from None
        if isinstance(v, bool) or a.shape not in shapes or not bound.holds(torch.from_numpy(a)):
            raise _invalid(want, v)
        return a.tolist()

    return Annotated[Any, AfterValidator(check), Want(want)]


def _learning_rate(v: Any) -> float | dict[str, float]:
    """A number > 0 for every learned part, or a mapping part -> number > 0."""
    parts = list(MPCParameters.PARTS)

    def positive(x: Any, sub: str = "") -> float:
        if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x) or x <= 0:
            raise _invalid("a number > 0" if sub else f"a number > 0 or a mapping from parts of {parts} to numbers > 0",
                           x, sub)
        return float(x)

    if not isinstance(v, Mapping):
        return positive(v)
    unknown = sorted(set(v) - set(parts))
    if unknown:
        raise PydanticCustomError("torchship", "unknown part(s) {unknown}; choose from {parts}",
                                  {"unknown": unknown, "parts": parts, "sub": "", "value": _show(v)})
    return {k: positive(x, f".{k}") for k, x in v.items()}


def _dpg_features(v: Any) -> list[str]:
    if isinstance(v, str) or not isinstance(v, Sequence) or not v or any(f not in DPG_FEATURES for f in v) \
            or len(set(v)) != len(v):
        raise _invalid(f"a non-empty list of distinct names from {list(DPG_FEATURES)}", v)
    return list(v)


def _learn(v: Any) -> list[str]:
    parts = MPCParameters.PARTS
    if isinstance(v, str) or not isinstance(v, Sequence) or any(p not in parts for p in v) or len(set(v)) != len(v):
        raise _invalid(f"a list of distinct names from {list(parts)}", v)
    return list(v)


SCHEDULE_KINDS = ("constant", "exponential", "step")
SCHEDULE_UNITS = ("missions", "updates")
_SCHEDULE_SPEC = ("kind", "gamma", "step_size")
_SCHEDULE_DEFAULT = {"every": "missions", "kind": "constant", "gamma": 1.0, "step_size": 1, "parts": {}}


def _schedule_spec(v: Mapping[str, Any], base: Mapping[str, Any], sub: str) -> dict[str, Any]:
    """kind / gamma / step_size of ``v`` over ``base``, checked (errors at ``sub``)."""
    out = {k: base[k] for k in _SCHEDULE_SPEC}
    for key, x in v.items():
        if key == "kind" and x not in SCHEDULE_KINDS:
            raise _invalid(f"one of {list(SCHEDULE_KINDS)}", x, f"{sub}.kind")
        if key == "gamma" and (isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x)
                               or not 0.0 < x <= 1.0):
            raise _invalid("a number > 0 and <= 1", x, f"{sub}.gamma")
        if key == "step_size" and (isinstance(x, bool) or not isinstance(x, int) or x < 1):
            raise _invalid("an integer >= 1", x, f"{sub}.step_size")
        out[key] = float(x) if key == "gamma" else x
    return out


def _schedule(v: Any) -> dict[str, Any]:
    """The learning-rate schedule: ``every`` (missions | updates), the ``kind``, ``gamma`` and
    ``step_size`` of every part, and ``parts``: a table per part overriding them (under its own
    key, as ``gamma`` is also the name of a part of theta)."""
    allowed = ["every", *_SCHEDULE_SPEC, "parts"]
    if not isinstance(v, Mapping):
        raise _invalid(f"a table of {allowed}", v)
    unknown = sorted(set(v) - set(allowed))
    if unknown:
        raise PydanticCustomError("torchship", "unknown field(s) {unknown}; allowed: {allowed}",
                                  {"unknown": unknown, "allowed": allowed, "sub": "", "value": _show(dict(v))})
    every = v.get("every", _SCHEDULE_DEFAULT["every"])
    if every not in SCHEDULE_UNITS:
        raise _invalid(f"one of {list(SCHEDULE_UNITS)}", every, ".every")
    out = {"every": every, **_schedule_spec({k: v[k] for k in _SCHEDULE_SPEC if k in v}, _SCHEDULE_DEFAULT, "")}
    per_part = v.get("parts", {})
    parts = list(MPCParameters.PARTS)
    if not isinstance(per_part, Mapping) or set(per_part) - set(parts):
        raise _invalid(f"a table from parts of {parts} to tables of {list(_SCHEDULE_SPEC)}", per_part, ".parts")
    out["parts"] = {}
    for part, spec in per_part.items():
        if not isinstance(spec, Mapping) or set(spec) - set(_SCHEDULE_SPEC):
            raise _invalid(f"a table of {list(_SCHEDULE_SPEC)}", spec, f".parts.{part}")
        out["parts"][part] = _schedule_spec(spec, out, f".parts.{part}")
    return out


# ---------------------------------------------------------------------- the schema
class _Section(BaseModel):
    # strict: no "1" -> 1, no 1 -> True; extra fields are errors; defaults pass the same checks
    # each field's docstring is its description (--print-config's comments)
    model_config = ConfigDict(extra="forbid", strict=True, validate_default=True, use_attribute_docstrings=True)


class MissionConfig(_Section):
    """``Mission.paper(seed, **mission)``: the plant's mission."""

    time_limit: Real(ge=0.5) = 240.0
    """seconds a mission may last; a ship that has not arrived by then stops there"""
    substeps: Integer(1) = 10
    """RK4 substeps of the plant per control step"""
    target_radius: Real(gt=0.0) = 1.0
    """metres from the target that count as arrived"""
    time_penalty: Real(ge=0.0) = 20.0
    """L's cost per step: the price of time"""
    danger_distance: Real(ge=0.0) = 0.3
    """d of L's obstacle term c^T max(0, h + d): the danger zone around each inflated obstacle"""


_RICCATI = RiccatiSettings()  # the defaults: one home, the settings object's


class RiccatiConfig(_Section):
    """The Riccati interior point's options (:class:`~torchship.mpc.backends.riccati.RiccatiSettings`)."""

    convexify: Boolean = _RICCATI.convexify
    """correct wrong inertia too (report a saddle) instead of keeping negative curvature in the step"""
    prox: Real(ge=0.0) = _RICCATI.prox
    """a proximal delta added to every Newton matrix"""
    push: Real(gt=0.0, le=1.0) = _RICCATI.push
    """how far a warm start's slacks and multipliers are pushed inside their bounds"""
    push_scale: OptionalReal(0.0) = _RICCATI.push_scale
    """the push as this times the NLP's KKT residual at the guess, within [1e-8, push] (null: always push)"""
    max_iter: Integer(1) = _RICCATI.max_iter
    """interior-point iterations per QP before the rescue"""
    jam_window: Integer(0) = _RICCATI.jam_window
    """stop a run whose last this many steps were all shorter than jam_step (0: never), restart once cold"""
    jam_step: Real(gt=0.0, le=1.0) = _RICCATI.jam_step
    """the step length below which a step counts as short"""
    rescue: Boolean = _RICCATI.rescue
    """solve a QP the interior point fails on with PIQP"""


class MPCConfig(_Section):
    """The scenario-tree RMPC's horizon and solver."""

    horizon: Integer(2) = 20
    """N, the prediction horizon in steps of dt = 0.5 s"""
    solver: Choice("riccati", "piqp", "clarabel") = "riccati"
    """the SQP's QP solver: riccati (structured interior point on the tree's stages), piqp or clarabel"""
    qp_tol: Real(gt=0.0, le=1e-3) = 1e-9
    """tolerance of each QP subproblem"""
    kkt_tol: Real(gt=0.0, le=0.1) = 1e-5
    """the scaled KKT residual at which the SQP has converged"""
    max_iter: Integer(1) = 50
    """SQP iterations per solve at most"""
    stall_iter: Integer(1) = 30
    """SQP iterations without a tenfold fall of the residual before the fallback takes over"""
    fallback: Choice("ipopt", "none") = "ipopt"
    """solver of the NLP where the SQP fails: ipopt (through CasADi) or none"""
    restart_progress: OptionalReal(0.0, unit="(metres)") = 1.0
    """metres of planned progress below which a warm V solve is also solved cold (null: never)"""
    riccati: RiccatiConfig = RiccatiConfig()
    """options of solver riccati"""


class ThetaConfig(_Section):
    """The MPC's parameters theta (initial values) and which parts are learned."""

    theta_h: Weights(NUM_OBSTACLES, _BOUNDS["theta_h"]) = 3.0
    """tightening h + theta^h <= 0 per scenario and obstacle (one number: all)"""
    state_weights: Weights(6, _BOUNDS["state_weights"]) = _per_scenario([1e-3, 1e-3, 0.0, 1e-4, 1e-4, 1e-4])
    """stage cost weights of the state (x, y, psi, u, v, r), per scenario"""
    input_weights: Weights(3, _BOUNDS["input_weights"]) = [[1e-2, 1e-2, 1e-2]] * NUM_SCENARIOS  # not / 10: see above
    """stage cost weights of the three thrusts, per scenario"""
    terminal_weights: Weights(6, _BOUNDS["terminal_weights"]) = _per_scenario([1e-2, 1e-2, 0.0, 1e-2, 1e-2, 1e-2])
    """quadratic terminal cost weights of the state, per scenario"""
    terminal_distance_weights: Weights(NUM_SCENARIOS, _BOUNDS["terminal_distance_weights"],
                                       per_scenario=False) = [10.0, 1.0, 1.0]
    """terminal cost per metre left to the target, per scenario"""
    terminal_smoothing: Real(gt=0.0) = 1.0
    """eps (m) of the terminal distance term c (sqrt(|p - p_ref|^2 + eps^2) - eps)"""
    omega: Weights(NUM_OBSTACLES, _BOUNDS["omega"], per_scenario=False) = 100.0
    """weight of the obstacle constraints' slacks over the horizon, per obstacle"""
    omega_f: Weights(NUM_OBSTACLES, _BOUNDS["omega_f"], per_scenario=False) = 100.0
    """weight of the obstacle constraints' slacks at the horizon's end, per obstacle"""
    learn: Annotated[Any, AfterValidator(_learn)] = ["theta_h", "terminal"]
    """the parts of theta that learn: theta_h, state_weights, input_weights, terminal, omega, omega_f, gamma"""


def _betas(v: Any) -> list[float]:
    """Adam's two decay rates, each in [0, 1)."""
    want = "two numbers, each >= 0 and < 1"
    if (not isinstance(v, (list, tuple)) or len(v) != 2
            or not all(isinstance(b, (int, float)) and not isinstance(b, bool) for b in v)):
        raise _invalid(want, v)
    if not all(math.isfinite(b) and 0.0 <= b < 1.0 for b in v):
        raise _invalid(want, v)
    return [float(b) for b in v]


class OptimizerConfig(_Section):
    """The optimiser over the learned parts (one parameter group per part)."""

    name: Choice("sgd", "adam", "rmsprop") = "adam"
    """the torch optimiser: sgd, adam or rmsprop"""
    # the pathwise learner's rates: Adam moves each coordinate by about lr per window while its
    # gradient keeps its sign (theta^h from 3 to ~0.5 in three missions), c by 1.5
    lr: Annotated[Any, AfterValidator(_learning_rate)] = {"theta_h": 0.3, "terminal": 1.5}
    """learning rate: one number, or one per learned part"""
    momentum: Real(ge=0.0, le=1.0) = 0.0
    """momentum of sgd and rmsprop"""
    betas: Annotated[Any, AfterValidator(_betas)] = [0.5, 0.999]
    """adam's decay rates of its two moments"""
    max_grad_norm: OptionalReal(0.0) = None
    """each part's gradient is clipped to this norm (null: no clipping)"""
    # lr of each part after k missions (or applied updates): lr * factor(k), with factor 1
    # (constant), gamma^k (exponential) or gamma^(k // step_size) (step); by default 0.75^k, so
    # the last missions' noisy gradients move theta by a fifth of the first's
    schedule: Annotated[Any, AfterValidator(_schedule)] = dict(_SCHEDULE_DEFAULT, kind="exponential", gamma=0.75)
    """each part's learning rate over missions or updates: constant, exponential or step"""


class ExplorationConfig(_Section):
    """Noise on the policy's thrust in the learning phase."""

    kind: Choice("gaussian", "ou", "none") = "none"  # the pathwise gradient needs none
    """noise on the thrust while learning: gaussian, ou (Ornstein-Uhlenbeck) or none"""
    sigma: Weights(3, per_scenario=False) = [0.1, 0.3, 0.3]
    """the noise's standard deviation per thruster"""
    decay: Real(gt=0.0, le=1.0) = 0.9995
    """factor on sigma per step"""
    sigma_min: Weights(3, per_scenario=False) = 0.0
    """sigma decays no lower than this"""
    time_constant: Real(gt=0.0) = 2.0
    """seconds of the ou noise's correlation"""


class LstdConfig(_Section):
    """:class:`~torchship.rl.LstdQLearningUpdate`'s options (``trainer.method: lstdq``)."""

    buffer_size: Integer(1) = 1000
    """transitions the replay buffer keeps"""
    batch_size: Integer(1) = 100
    """transitions drawn for each Gauss-Newton step"""
    update_every: Integer(1) = 10
    """transitions between two steps"""
    ridge: Real(gt=0.0) = 1e-2
    """added to the Gauss-Newton matrix's diagonal"""
    max_step_norm: OptionalReal(0.0) = 1.0
    """the step's norm at most (null: no limit)"""


class DPGConfig(_Section):
    """``trainer.method: dpg``: when theta steps, the critic's ridge and the baseline's features
    (:class:`~torchship.rl.DPGUpdate`)."""

    batch_missions: Integer(1) = 2
    """an update at the end of every n-th mission's learning phase ..."""
    batch_steps: Integer(0) = 0
    """... or every n learning transitions (0: missions only)"""
    min_samples: Integer(1) = 10
    """a batch with fewer kept transitions is dropped"""
    ridge: Real(ge=0.0) = 1e-2
    """ridge of the critic's and the baseline's LSTD fits"""
    trace_decay: Real(ge=0.0, le=1.0) = 1.0
    """lambda of LSTD(lambda); 1: the observed cost-to-go"""
    features: Annotated[Any, AfterValidator(_dpg_features)] = ["value"]
    """the baseline's state features phi(s): constant, distance, value"""


def _perturbation(v: Any) -> dict[str, Any]:
    """A table from theta's parameter names to perturbation sizes: a number or a (nested)
    list of numbers, each finite and >= 0 (shapes are checked against theta when built)."""
    if not isinstance(v, Mapping) or not v:
        raise _invalid("a non-empty table from theta's parameter names (e.g. theta_h, "
                       "terminal_cost.distance_weights) to sizes >= 0", v)
    def numbers(x: Any) -> bool:  # no strings, no booleans (YAML's true is not 1), at any depth
        if isinstance(x, (list, tuple)):
            return all(numbers(e) for e in x)
        return isinstance(x, (int, float)) and not isinstance(x, bool)

    out = {}
    for name, size in v.items():
        want = "a number or a (nested) list of numbers >= 0"
        if not numbers(size):
            raise _invalid(want, size, f".{name}")
        try:
            a = np.asarray(size, dtype=float)
        except ValueError:  # ragged lists
            raise _invalid(want, size, f".{name}") from None
        if not np.isfinite(a).all() or (a < 0).any():
            raise _invalid(want, size, f".{name}")
        out[str(name)] = a.tolist()
    return out


class SPSAConfig(_Section):
    """``trainer.method: spsa`` (:class:`~torchship.rl.SPSAUpdate`): the perturbation size c
    per parameter of theta; Delta has the shape of the size given (a number: one sign for the
    whole tensor; ``[[1, 1]]`` for theta^h [3, 2]: one per obstacle, shared by the scenarios; a
    0 leaves a coordinate out).  The default: one theta^h for all obstacles and scenarios (+-1)
    and the nominal terminal distance weight c (+-5); with one theta^h per obstacle, the other
    obstacle's effect on J+ - J- drowned the weaker one's in 6 pairs (docs/design.md)."""

    perturbation: Annotated[Any, AfterValidator(_perturbation)] = {
        "theta_h": 1.0, "terminal_cost.distance_weights": [5.0, 0.0, 0.0]}
    """size c per perturbed parameter of theta (a number, or a list shaped as its coordinates)"""
    decay: Real(ge=0.0) = 0.3
    """the k-th pair's size is perturbation / (k + 1)^decay"""


def _critic_features(v: Any) -> list[str]:
    names = list(v) if isinstance(v, (list, tuple)) else None
    if names is None or any(n not in CRITIC_FEATURES for n in names) or len(set(names)) != len(names):
        raise _invalid(f"a list of distinct names from {list(CRITIC_FEATURES)}", v)
    return names


class PathwiseConfig(_Section):
    """``trainer.method: pathwise`` (:class:`~torchship.rl.PathwiseUpdate`): the closed loop's
    pathwise gradient over windows of ``window`` steps (0: the whole learning phase), the tail
    valued by a critic learned by LSTD(lambda) on the transitions.  ``coordinates`` names what
    learns, as ``spsa.perturbation`` does (a scale whose shape is the coordinates' shape: a
    number ties every entry, 0 leaves an entry out)."""

    # one theta^h per obstacle (shared by the scenarios) and the nominal terminal distance weight c
    coordinates: Annotated[Any, AfterValidator(_perturbation)] = {
        "theta_h": [[1.0, 1.0]], "terminal_cost.distance_weights": [1.0, 0.0, 0.0]}
    """what learns: a scale per parameter of theta (a number ties every entry, 0 leaves one out)"""
    window: Integer(0) = 20
    """steps per window of the pathwise gradient (0: the whole learning phase)"""
    features: Annotated[Any, AfterValidator(_critic_features)] = ["distance"]
    """the critic's state features for the tail's value"""
    trace_decay: Real(ge=0.0, le=1.0) = 0.9
    """lambda of the critic's LSTD(lambda)"""
    ridge: Real(ge=0.0) = 1e-3
    """ridge of the critic's LSTD fit"""
    buffer_size: Integer(1) = 5000
    """transitions the critic's fit keeps"""


class TrainerConfig(_Section):
    """:class:`~trainers.trainer.Trainer`'s options.  ``method``: ``q`` is the paper's
    update (:class:`~torchship.rl.QLearningUpdate`), ``lstdq`` the second-order one over a replay
    buffer (:class:`~torchship.rl.LstdQLearningUpdate`, options in ``lstd``; its step is
    ``optimizer.lr`` times the Gauss-Newton direction, so the rates are step fractions, ~0.01-1),
    ``dpg`` the deterministic policy gradient (:class:`~torchship.rl.DPGUpdate`, options in
    ``dpg``; no Q solve), ``spsa`` the closed-loop cost's gradient from two rollouts of each
    training mission at theta +- c Delta (:class:`~torchship.rl.SPSAUpdate`, options in
    ``spsa``; learning and exploration off in them), ``pathwise`` the closed loop's own
    gradient through the MPC and the plant with a TD-learned critic for the tail
    (:class:`~torchship.rl.PathwiseUpdate`, options in ``pathwise``; no Q solve)."""

    method: Choice("q", "lstdq", "dpg", "spsa", "pathwise") = "pathwise"
    """learning method: pathwise (the default), q (the paper's Q-learning), lstdq, dpg or spsa"""
    lstd: LstdConfig = LstdConfig()
    """options of method lstdq"""
    dpg: DPGConfig = DPGConfig()
    """options of method dpg"""
    spsa: SPSAConfig = SPSAConfig()
    """options of method spsa"""
    pathwise: PathwiseConfig = PathwiseConfig()
    """options of method pathwise"""
    gamma: Real(gt=0.0, le=1.0) = 1.0
    """discount factor of the TD error"""
    cost_scale: Real(gt=0.0) = 0.2
    """kappa: L's unit (W per step) in the MPC's cost units"""
    terminal_weight_scale: Real(ge=1.0) = 10.0
    """factor (>= 1) on the terminal controller's quadratic terminal weights"""
    terminal_position_weights: Weights(NUM_SCENARIOS, per_scenario=False) = [3.0, 0.3, 0.3]
    """the terminal controller's stage weights on the position (x, y), per scenario"""
    observer: Choice("current", "additive", "none") = "current"
    """the MPCs' model of the current: current (estimated uniform current), additive (offset-free) or none"""
    observer_gain: Real(gt=0.0, le=1.0, hint="null no longer turns the observer off: trainer.observer: none does") = 0.3
    """the observer's filter gain per step"""
    observe_in_learning: Boolean = True
    """the learning MPC predicts with the observer's estimate too (else only the terminal controller)"""
    reuse_value_solve: Boolean = True
    """step k+1's V solve serves as its action too: two solves per step, the action one update behind"""
    record_predictions: Boolean = True
    """keep each step's predicted paths (figure a)"""


class EvaluationConfig(_Section):
    """The evaluation of the initial and the learned theta (learning off)."""

    missions: Integer(0) = 16
    """evaluation missions, each run with the initial and the learned theta, learning off"""
    workers: Integer(1) = 2
    """processes the evaluation runs in"""


class Config(_Section):
    """The whole configuration; every field has its default (the paper's experiment)."""

    seed: Integer(0, 2**32 - 1) = 0
    """seed of the missions' currents and winds and of the exploration noise"""
    missions: Integer(1) = 7
    """training missions"""
    mission: MissionConfig = MissionConfig()
    """the plant's missions (Mission.paper)"""
    mpc: MPCConfig = MPCConfig()
    """the scenario-tree RMPC's horizon and solver"""
    theta: ThetaConfig = ThetaConfig()
    """the MPC's parameters theta (initial values) and which parts learn"""
    optimizer: OptimizerConfig = OptimizerConfig()
    """the optimiser of the learned parts"""
    exploration: ExplorationConfig = ExplorationConfig()
    """noise on the policy's thrust while learning"""
    trainer: TrainerConfig = TrainerConfig()
    """the learning loop"""
    evaluation: EvaluationConfig = EvaluationConfig()
    """the evaluation of the initial and the learned theta"""

    @model_validator(mode="after")
    def _consistent(self) -> "Config":
        lr, learn = self.optimizer.lr, self.theta.learn
        if isinstance(lr, Mapping) and set(learn) - set(lr):
            raise PydanticCustomError(
                "torchship_cross", "optimizer.lr: has no learning rate for the learned part(s) {missing} "
                "(theta.learn = {learn})", {"missing": sorted(set(learn) - set(lr)), "learn": learn})
        if self.trainer.method == "lstdq" and self.optimizer.name != "sgd":
            raise PydanticCustomError(
                "torchship_cross", "optimizer.name: must be sgd with trainer.method: lstdq (its step is lr times the "
                "Newton direction; {name} would rescale it), got {name}", {"name": self.optimizer.name})
        ex = self.exploration
        if np.any(np.asarray(ex.sigma_min) > np.max(np.asarray(ex.sigma))):
            raise PydanticCustomError("torchship_cross", "exploration.sigma_min: must be <= exploration.sigma, got {v}",
                                      {"v": ex.sigma_min})
        return self


def tightening_clearance(mission: Mission, theta_h: Any) -> list[dict[str, float]]:
    """Extra clearance the tightening h + theta^h <= 0 keeps on each obstacle's axes (m).

    h + theta <= 0 is the inflated ellipse (radii r + r_o) scaled by sqrt(1 + theta)
    (:func:`~torchship.mpc.parameters.tightening_scale`), so on the axes the ship's circle
    stays (r + r_o)(sqrt(1 + theta) - 1) off the obstacle.  Uses the nominal scenario's theta^h
    (row 0 when per scenario).
    """
    th = np.broadcast_to(np.asarray(theta_h, dtype=float), (NUM_SCENARIOS, len(mission.obstacles)))[0]
    out = []
    for t, obs in zip(th, mission.obstacles):
        grow = float(tightening_scale(t)) - 1.0
        rx, ry = obs.inflated_radii.tolist()
        out.append({"theta_h": float(t), "north_axis": rx * grow, "east_axis": ry * grow})
    return out
