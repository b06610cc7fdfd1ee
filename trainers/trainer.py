r"""Learning over missions with the scenario-tree RMPC as function approximator (paper
Sections "Reinforcement Learning" and "Simulation", eq. Qlearning).

One learning step at state :math:`s_k` (MPC solves in brackets; :meth:`Trainer._rollout`
is this loop, :meth:`Trainer._learning_step` steps 4-5):

1. [V] :math:`V_\theta(s_k)` gives :math:`\pi_\theta(s_k)`; the applied action is
   :math:`a_k = \mathrm{clip}(\pi_\theta(s_k) + \text{noise})`;
2. [Q] :math:`Q_\theta(s_k, a_k)`, warm-started from the V solve at the same state and with its
   model of the current;
3. the plant steps to :math:`s_{k+1}` and returns :math:`L(s_k, a_k)`; the observer sees the
   transition (:class:`ObservedModel`);
4. [V] :math:`V_\theta(s_{k+1})` (warm-started from the Q solve, shifted one stage);
5. :math:`\delta_k = \kappa L + \gamma V_\theta(s_{k+1}) - Q_\theta(s_k, a_k)` and the learner's
   guarded step (:class:`torchship.rl.QLearningUpdate`: semi-gradient, projection, skip on
   failed solves; or :class:`torchship.rl.LstdQLearningUpdate`, which stores the transition and
   takes a Gauss-Newton step over its replay buffer every few transitions).  :math:`\kappa`
   (``cost_scale``, default 1 = the paper's rule) converts L's unit (W per step) into the MPC's
   cost unit, see the constructor.

The V solve of step 4 is step k+1's V solve of step 1, so a step costs **two** solves
(``reuse_value_solve=True``, the default).  The price: the action at :math:`s_{k+1}` is the
policy of the parameters *before* update k (one update behind); ``reuse_value_solve=False``
re-solves V after the update (three solves per step) for the exact on-policy action.

Learning on a mission stops the first time the RMPC predicts the target as its terminal state
(the nominal scenario's :math:`x_{1,N}` within the target radius, as in the paper); from then on
a *terminal controller* -- the same MPC without updates, with its terminal weights raised by
``terminal_weight_scale``, its stage weights on the position (x, y) set to
``terminal_position_weights`` (a decisive approach; the learning MPC's own position pull is
weak by design, its time-to-go is in the terminal cost's distance term; see
``scripts/terminal_approach.py``)
and, by default, a prediction model with the estimated current (``observer = "current"``:
:class:`torchship.mpc.CurrentObserver`, running all mission; ``"additive"`` is the offset-free
x+ = f(x, u) + d_hat of :class:`torchship.mpc.PredictionErrorObserver`) -- brings the ship in,
one solve per step and no exploration (why a model of the current: docs/design.md, "The
training loop").
``observe_in_learning`` (default on) gives the learning MPC -- its acting V, the V and Q of
the TD error, and the evaluation -- the observer's model as well; off, the learning phase is
the paper's RMPC, which meets the unknown current by tightening alone.  On is what works here:
with it the five-seed campaign has no collision (docs/results.md); off, the ship drifted into
obstacles in 4 of 5 seeds (docs/design.md).

**The learner** (``update``, a :class:`torchship.rl.Learner`) says what its step needs, and the
loop provides it without asking which method it runs: the Q solve of step 2
(``needs_q_solve``), a fresh V(s+) after an applied update (``resolve_after_update``), or whole
paired rollouts instead of steps (``paired_rollouts``).  :class:`torchship.rl.QLearningUpdate` is the above,
:class:`torchship.rl.LstdQLearningUpdate` its second-order replacement (same steps).  The
deterministic policy gradient with a compatible critic (:class:`torchship.rl.DPGUpdate`) drops
step 2 (no Q solve, so a learning step costs **one** solve): the acting V solve of step 1
also gives :math:`\nabla_\theta \pi_\theta(s_k)` through the MPC's sensitivities, each
transition (its exploration :math:`a_k - \pi_\theta(s_k)`, :math:`\kappa L`, the state
features :math:`\phi(s_k)`, :math:`\phi(s_{k+1})` of ``dpg_features``) goes into a batch, and
at the end of the learning phase of every ``batch_episodes``-th mission (or every
``batch_steps`` transitions) the critic is fitted by LSTD(lambda) and theta takes one optimiser
step :math:`\theta \leftarrow \theta - \alpha \widehat{\nabla_\theta J}`.

**Paired rollouts** (:class:`torchship.rl.SPSAUpdate`): a training mission is run twice, at
:math:`\theta \pm c \odot \Delta`, learning and exploration off (the evaluation's closed loop,
terminal controller included), and theta takes one optimiser step on
:math:`(J^+ - J^-) / (\theta^+ - \theta^-)` per perturbed coordinate: the closed-loop cost's own
gradient, estimated with common random numbers (both rollouts have the mission's current, wind
and start).  The mission's record is the theta+ rollout's, with the theta- rollout's summary in
``MissionRecord.paired``, the theta^h the pair is centred on in its steps and theta after the
step in ``theta_end``.

Every mission starts with a cold solve, so a mission is a function of (theta, optimiser and
learning-rate schedule state, the learner's state -- an LSTD learner's buffer and generator, an
SPSA learner's sign generator --,
exploration state, mission) alone; checkpoints are therefore taken between missions and a
resumed run is bit-identical to an uninterrupted one.

This module is the loop; its helpers have modules of their own: :mod:`trainers.observed_model`
(the MPCs' model of the current, the solve counts), :mod:`trainers.terminal` (when and how the
terminal controller takes over), :mod:`trainers.pathwise_window` (the pathwise learner's
window) and :mod:`trainers.records` (the step and mission records).
"""

from __future__ import annotations

import copy
import math
import time
import warnings
from collections.abc import Mapping, Sequence
from typing import Any, Protocol

import torch
from torch import Tensor

from torchship.environment import Mission, ShipEnv
from torchship.mpc import PredictionErrorObserver, ScenarioTreeMPC, Solution
from torchship.rl import Exploration, Learner, NoExploration, QLearningUpdate, Transition, UpdateResult
from trainers.observed_model import OBSERVERS, ObservedModel
from trainers.pathwise_window import PathwiseWindow
from trainers.records import MissionRecord, StepRecord, step_record
from trainers.terminal import hand_over, predicts_target, sync_terminal_controller

# ObservedModel, OBSERVERS, sync_terminal_controller and the records have their own modules;
# they are importable from here too, where the loop that uses them lives
__all__ = [
    "Trainer", "QLearningTrainer", "ObservedModel", "OBSERVERS", "StepRecord", "MissionRecord", "Callback",
    "sync_terminal_controller", "theta_snapshot", "DPG_FEATURES", "dpg_features",
]

DTYPE = torch.float64

#: when ``Trainer(lr_scheduler=...)`` steps: after each training mission or each applied update
SCHEDULE_UNITS = ("missions", "updates")

#: the DPG baseline's state features phi(s) (:func:`dpg_features`)
DPG_FEATURES = ("constant", "distance", "value")


def dpg_features(names: Sequence[str], state: Tensor, value: Tensor, target: Tensor) -> Tensor:
    """The DPG baseline's features phi(s) [len(names)]: ``constant`` 1, ``distance`` the
    distance to the target (m; L prices time, so the cost-to-go grows with it), ``value`` the
    MPC's own V_theta(s) (detached; kappa makes it about the cost-to-go in the MPC's units)."""
    table = {"constant": 1.0, "distance": float(torch.linalg.vector_norm(state[:2] - target)),
             "value": float(value.detach())}
    return torch.tensor([table[n] for n in names], dtype=DTYPE)


class Callback(Protocol):
    """Optional hooks; any subset of these methods may be defined."""

    def on_mission_start(self, trainer: Trainer, index: int, mission: Mission) -> None: ...
    def on_step(self, trainer: Trainer, record: StepRecord) -> None: ...
    def on_mission_end(self, trainer: Trainer, record: MissionRecord) -> None: ...


# ---------------------------------------------------------------------- MPC helpers
def theta_snapshot(theta: torch.nn.Module) -> dict[str, Any]:
    """All of theta as nested lists, named as in ``theta.named_parameters()``."""
    return {name: p.detach().tolist() for name, p in theta.named_parameters()}


def _check_compatible(mpc: ScenarioTreeMPC, mission: Mission, index: int) -> None:
    """The MPC is built for one target and one set of obstacles: missions must share them."""
    if not torch.equal(mpc.x_ref[:2], mission.target):
        raise ValueError(f"missions[{index}].target {mission.target.tolist()} differs from the MPC's "
                         f"x_ref {mpc.x_ref[:2].tolist()}")
    if list(mpc.obstacles) != list(mission.obstacles):
        raise ValueError(f"missions[{index}] has other obstacles than the MPC")
    if abs(mpc.dt - mission.dt) > 1e-12:
        raise ValueError(f"missions[{index}].dt = {mission.dt} differs from the MPC's dt = {mpc.dt}")


# ---------------------------------------------------------------------- the observed model
# ---------------------------------------------------------------------- the trainer
class Trainer:
    """Learning of the MPC's theta over a list of missions by any learner (see the module docstring).

    Args:
        mpc: the learning MPC (its ``theta`` is what the optimiser updates).
        missions: the training missions, run in order (same target and obstacles as ``mpc``).
        optimizer: a ``torch.optim`` optimiser over (part of) ``mpc.theta``.
        exploration: noise on the policy (:mod:`torchship.rl.exploration`); None for none.
        gamma: the MDP discount in (0, 1] (paper: 1).
        cost_scale: kappa > 0 in delta = kappa L + gamma V(s+) - Q: the unit of L (W per step)
            in the MPC's cost units.  A positive factor on L leaves the RL problem's optimal
            policy unchanged (it scales Q* and V*), so it only says which Q_theta the MPC's
            cost scale can fit; J is always reported in L's own units.
        max_grad_norm: gradient-norm clipping (> 0), or None.
        update: the learner over ``optimizer``, a :class:`~torchship.rl.Learner`: a TD learner
            (:class:`~torchship.rl.QLearningUpdate`, :class:`~torchship.rl.LstdQLearningUpdate`:
            Q and V solves per step) or :class:`~torchship.rl.DPGUpdate` (one V solve per step)
            or :class:`~torchship.rl.SPSAUpdate` (two rollouts per mission, learning off); what a
            step needs is the learner's class attributes (``needs_q_solve``,
            ``resolve_after_update``, ``paired_rollouts``).  None builds a ``QLearningUpdate``
            from ``gamma`` and ``max_grad_norm``, which are then the learner's own business.
        lr_scheduler: a ``torch.optim.lr_scheduler`` scheduler of ``optimizer``, stepped after
            each training mission or each applied update (``schedule_every``), or None.
        schedule_every: ``"missions"`` or ``"updates"``.
        terminal_weight_scale: factor (>= 1) on the terminal controller's quadratic terminal
            weights; 1 gives the plain learned MPC.
        terminal_position_weights: its stage weights on the position (x, y), one per
            scenario [M] (>= 0); None keeps the learned theta's.
        observer: ``"current"`` (:class:`~torchship.mpc.CurrentObserver`), ``"additive"``
            (:class:`~torchship.mpc.PredictionErrorObserver`) or None (the plain MPC model):
            the model the terminal controller (and, with ``observe_in_learning``, the learning
            MPC) predicts with.
        observer_gain: beta in (0, 1] of the observer's filter.
        observe_in_learning: the learning MPC (and its V, Q in the TD error) uses it too.
        reuse_value_solve: V(s+) of the TD error is also the next step's acting solve (two solves
            per step); False re-solves V after each update (three).  DPG ignores it: it re-solves
            V(s+) after an update within a learning phase, and only then.
        dpg_features: the DPG baseline's state features, names from :data:`DPG_FEATURES`.
        pathwise_window: K, the steps of a pathwise learner's window (0: the whole learning
            phase, one step per mission); the window also ends at the hand-over.
        record_predictions: keep each step's predicted scenario positions (for the figures).
        callbacks: objects with any of ``on_mission_start``, ``on_step``, ``on_mission_end``.

    Attributes:
        records: completed training missions (:class:`MissionRecord`), in order.
        update: the learner (its ``counts`` are the update and skip counts).
    """

    def __init__(
        self,
        mpc: ScenarioTreeMPC,
        missions: Sequence[Mission],
        optimizer: torch.optim.Optimizer,
        exploration: Exploration | None = None,
        *,
        gamma: float = 1.0,
        cost_scale: float = 1.0,
        max_grad_norm: float | None = None,
        update: Learner | None = None,
        lr_scheduler: torch.optim.lr_scheduler.LRScheduler | None = None,
        schedule_every: str = "missions",
        terminal_weight_scale: float = 10.0,
        terminal_position_weights: Sequence[float] | Tensor | None = None,
        observer: str | None = "current",
        observer_gain: float = 0.3,
        observe_in_learning: bool = True,
        reuse_value_solve: bool = True,
        record_predictions: bool = True,
        callbacks: Sequence[Any] = (),
        dpg_features: Sequence[str] = ("value",),
        pathwise_window: int = 0,
    ) -> None:
        if not isinstance(mpc, ScenarioTreeMPC):
            raise ValueError(f"mpc must be a ScenarioTreeMPC, got {type(mpc).__name__}")
        missions = list(missions)
        for i, m in enumerate(missions):
            if not isinstance(m, Mission):
                raise ValueError(f"missions[{i}] must be a Mission, got {type(m).__name__}")
            _check_compatible(mpc, m, i)
        if not (math.isfinite(cost_scale) and cost_scale > 0):
            raise ValueError(f"cost_scale must be > 0, got {cost_scale}")
        if not (math.isfinite(terminal_weight_scale) and terminal_weight_scale >= 1.0):
            raise ValueError(f"terminal_weight_scale must be >= 1, got {terminal_weight_scale}")
        self.terminal_position_weights = None
        if terminal_position_weights is not None:
            w = torch.as_tensor(terminal_position_weights, dtype=torch.float64)
            M = mpc.tree.num_scenarios
            if w.shape != (M,) or not bool(torch.isfinite(w).all()) or bool((w < 0).any()):
                raise ValueError(f"terminal_position_weights must be {M} finite numbers >= 0 (one per scenario), "
                                 f"got {w.tolist()}")
            self.terminal_position_weights = w
        self.mpc, self.missions = mpc, missions
        self.optimizer = optimizer
        lo, hi = mpc.vessel.a_min, mpc.vessel.a_max
        self.exploration = exploration if exploration is not None else NoExploration(lo, hi)
        if update is None:
            update = QLearningUpdate(optimizer, project=mpc.theta.project_, gamma=gamma, max_grad_norm=max_grad_norm)
        if not isinstance(update, Learner):
            raise ValueError(f"update must be a torchship.rl.Learner, got {type(update).__name__}")
        if update.optimizer is not optimizer:
            raise ValueError("update must step the trainer's optimizer")
        if lr_scheduler is not None and lr_scheduler.optimizer is not optimizer:
            raise ValueError("lr_scheduler must schedule the trainer's optimizer")
        if schedule_every not in SCHEDULE_UNITS:
            raise ValueError(f"schedule_every must be one of {list(SCHEDULE_UNITS)}, got {schedule_every!r}")
        self.update = update
        self.lr_scheduler, self.schedule_every = lr_scheduler, schedule_every
        if not (isinstance(pathwise_window, int) and not isinstance(pathwise_window, bool) and pathwise_window >= 0):
            raise ValueError(f"pathwise_window must be an integer >= 0 (0: the whole learning phase), "
                             f"got {pathwise_window!r}")
        self.pathwise_window = pathwise_window
        names = list(dpg_features)
        if not names or any(n not in DPG_FEATURES for n in names) or len(set(names)) != len(names):
            raise ValueError(f"dpg_features must be distinct names from {list(DPG_FEATURES)}, got {names}")
        self.dpg_features = names
        self.cost_scale = float(cost_scale)
        self.terminal_weight_scale = float(terminal_weight_scale)
        self.reuse_value_solve = bool(reuse_value_solve)
        self.record_predictions = bool(record_predictions)
        self.callbacks = list(callbacks)
        self.terminal = mpc.clone()  # its theta is synchronised at each hand-over
        if observer is not None and observer not in OBSERVERS:
            raise ValueError(f"observer must be one of {sorted(OBSERVERS)} or None, got {observer!r}")
        self.observer, self.observer_gain = observer, observer_gain
        PredictionErrorObserver(mpc.vessel, mpc.dt, observer_gain)  # validates the gain
        self.observe_in_learning = bool(observe_in_learning)
        self.env_state: dict[str, Any] | None = None
        self.records: list[MissionRecord] = []

    # ------------------------------------------------------------------ public API
    @property
    def solves_q(self) -> bool:
        """A learning step solves Q(s_k, a_k) (the learner's ``needs_q_solve``)."""
        return self.update.needs_q_solve

    @property
    def paired(self) -> bool:
        """A training mission is a pair of rollouts (the learner's ``paired_rollouts``)."""
        return self.update.paired_rollouts

    @property
    def pathwise(self) -> bool:
        """The learner learns from windows of the closed loop (its ``windowed``)."""
        return self.update.windowed

    @property
    def next_mission(self) -> int:
        """Index of the next training mission to run."""
        return len(self.records)

    @property
    def done(self) -> bool:
        return self.next_mission >= len(self.missions)

    def train(self, max_missions: int | None = None) -> list[MissionRecord]:
        """Run the remaining training missions (at most ``max_missions``); returns their records."""
        out = []
        while not self.done and (max_missions is None or len(out) < max_missions):
            out.append(self.run_mission())
        return out

    def run_mission(self) -> MissionRecord:
        """Run (and learn on) the next training mission; appends and returns its record."""
        if self.done:
            raise RuntimeError("all training missions have been run")
        index = self.next_mission
        if self.update.paired_rollouts:
            rec = self._paired_mission(index)
        else:
            rec = self._rollout(self.mpc, self.terminal, self.missions[index], index, "train", learn=True,
                                exploration=self.exploration, record_predictions=self.record_predictions,
                                callbacks=self.callbacks)
        if self.schedule_every == "missions":
            self._schedule()
        self.records.append(rec)
        self._emit("on_mission_end", rec)
        return rec

    def evaluate(self, missions: Sequence[Mission], theta_state: Mapping[str, Tensor] | None = None,
                 record_predictions: bool = False, callbacks: Sequence[Any] = ()) -> list[MissionRecord]:
        """Closed loop with learning and exploration off, on fresh copies of the MPC with
        ``theta_state`` (default: the current theta); same hand-over to the terminal controller.
        ``callbacks`` (not the trainer's) see these missions."""
        mpc = self.mpc.clone(theta_state)
        term = mpc.clone()
        out = []
        for i, m in enumerate(missions):
            _check_compatible(self.mpc, m, i)
            rec = self._rollout(mpc, term, m, i, "eval", learn=False, exploration=None,
                                record_predictions=record_predictions, callbacks=callbacks)
            self._emit("on_mission_end", rec, callbacks=callbacks)
            out.append(rec)
        return out

    # ------------------------------------------------------------------ checkpointing
    def state_dict(self) -> dict[str, Any]:
        """theta, optimiser, learning-rate schedule, exploration (RNG included), the learner's state
        (counters; an LSTD learner's buffer and generator; an SPSA learner's sign generator), the records so far and
        torch's global RNG: everything a bit-identical resume between missions needs.  ``env``
        is where the last mission's plant and wind ended (for inspection: the next mission's
        env is reset from its own seed)."""
        return {
            "env": self.env_state,
            "theta": {k: v.detach().clone() for k, v in self.mpc.theta.state_dict().items()},
            "optimizer": copy.deepcopy(self.optimizer.state_dict()),
            "exploration": self.exploration.state_dict(),
            "update": self.update.state_dict(),
            "lr_scheduler": None if self.lr_scheduler is None else self.lr_scheduler.state_dict(),
            "records": [r.to_dict() for r in self.records],
            "missions": [m.to_dict() for m in self.missions[: self.next_mission]],
            "torch_rng": torch.get_rng_state(),
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore :meth:`state_dict`; the completed missions must be this trainer's first ones."""
        done = [Mission.from_dict(m) for m in state["missions"]]
        if len(done) > len(self.missions) or any(a != b for a, b in zip(done, self.missions)):
            raise ValueError("the checkpoint's completed missions are not this trainer's first missions")
        with torch.no_grad():
            self.mpc.theta.load_state_dict(state["theta"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.exploration.load_state_dict(state["exploration"])
        self.update.load_state_dict(state["update"])
        if self.lr_scheduler is not None and state.get("lr_scheduler") is not None:
            self.lr_scheduler.load_state_dict(state["lr_scheduler"])
        self.records = [MissionRecord.from_dict(r) for r in state["records"]]
        self.env_state = state.get("env")
        torch.set_rng_state(state["torch_rng"])

    # ------------------------------------------------------------------ internals
    def _emit(self, hook: str, *args: Any, callbacks: Sequence[Any] | None = None) -> None:
        for cb in self.callbacks if callbacks is None else callbacks:
            fn = getattr(cb, hook, None)
            if fn is not None:
                fn(self, *args)

    def _schedule(self) -> None:
        """One step of the learning-rate schedule (before this mission's checkpoint)."""
        if self.lr_scheduler is None:
            return
        with warnings.catch_warnings():  # a mission without an applied update is no misuse
            warnings.filterwarnings("ignore", message=r"Detected call of `lr_scheduler.step\(\)` before")
            self.lr_scheduler.step()

    def _after_update(self, result: UpdateResult | None) -> None:
        """The schedule per applied update, for every learner (DPG's batch updates and SPSA's
        pair updates count as TD steps do)."""
        if result is not None and result.applied and self.schedule_every == "updates":
            self._schedule()

    def _new_model(self) -> ObservedModel:
        """A fresh observed model for one mission (the observer starts from zero current)."""
        observer = None if self.observer is None else OBSERVERS[self.observer](self.mpc.vessel, self.mpc.dt,
                                                                                 self.observer_gain)
        return ObservedModel(observer, self.observe_in_learning)

    def _act(self, sol: Solution, plan: Tensor | None, age: int) -> tuple[Tensor, str, Tensor | None, int]:
        """pi(s) and where it came from, and the plan to fall back on.

        A converged solve gives its first input and becomes the plan (its nominal scenario's
        inputs [N, 3]).  After a failed solve the plan's next input is applied (the plan
        shifted by the steps since it was made, the usual MPC fallback) while it lasts, else
        the failed iterate's first input if finite, else mid-range thrust (sources "solve",
        "plan", "iterate", "mid-range").  A failed SQP iterate is no plan (docs/design.md,
        "The training loop").
        """
        lo, hi = self.mpc.vessel.a_min, self.mpc.vessel.a_max
        if sol.ok:
            a, source, plan, age = sol.action.detach(), "solve", sol.inputs[0].detach(), 0
        else:
            age += 1
            if plan is not None and age < plan.shape[0]:
                a, source = plan[age], "plan"
            elif bool(torch.isfinite(sol.action).all()):
                a, source = sol.action.detach(), "iterate"
            else:
                a, source = 0.5 * (lo + hi), "mid-range"
        return torch.minimum(torch.maximum(a, lo), hi), source, plan, age

    def _learning_step(self, mpc: ScenarioTreeMPC, model: ObservedModel, mission: Mission, v: Solution,
                       q: Solution | None, pi: Tensor, action: Tensor, cost: float, state: Tensor,
                       next_state: Tensor, terminated: bool, truncated: bool) -> tuple[Solution | None, UpdateResult]:
        """The learner's step at s_k: V(s_{k+1}), the transition and the learner's update.

        For Q-learning delta = kappa L + gamma V(s_{k+1}) - Q(s_k, a_k) and one guarded step; for
        DPG d pi / d theta from the acting solve ``v``, a_k - pi(s_k), phi(s_k), kappa L and
        phi(s_{k+1}) into its batch.  The learning phase ends with this transition when the
        mission ends or V(s_{k+1}) predicts the target (the rollout then hands over).  Returns
        the solve that acts at s_{k+1} (None at the end of the mission) and what the learner did.
        """
        v_next = None if terminated else model.value(mpc, next_state, "learn")  # on the target set V = 0
        solved = v if q is None else q  # the solve the learner differentiates
        ok = solved.ok and (v_next is None or v_next.ok)
        ends = terminated or truncated or (v_next is not None and v_next.ok and predicts_target(v_next, mission))
        phi = dpg_features(self.dpg_features, state, v.value, mission.target)
        phi_next = (torch.zeros_like(phi) if v_next is None
                    else dpg_features(self.dpg_features, next_state, v_next.value, mission.target))
        res = self.update.learn(Transition(
            cost=self.cost_scale * cost, q=None if q is None else q.value,
            v_next=0.0 if v_next is None else v_next.value, policy=v.action, exploration=action - pi,
            features=phi, next_features=phi_next, ok=ok, terminal=terminated, end_episode=ends))
        if v_next is not None and not truncated and self._resolve_next(res, ends):
            v_next = model.value(mpc, next_state, "learn")
        return v_next, res

    def _resolve_next(self, result: UpdateResult, ends: bool) -> bool:
        """Whether V(s_{k+1}) is solved again after the learner's step.

        A learner that differentiates the acting policy needs the updated theta's own solve (and
        its graph: autograd refuses one whose theta changed in place) after an applied update
        within the learning phase; otherwise ``reuse_value_solve`` decides.
        """
        if self.update.resolve_after_update:
            return result.applied and not ends
        return not self.reuse_value_solve

    def _rollout(self, mpc: ScenarioTreeMPC, term: ScenarioTreeMPC, mission: Mission, index: int, kind: str,
                 *, learn: bool, exploration: Exploration | None, record_predictions: bool,
                 callbacks: Sequence[Any], theta_of: ScenarioTreeMPC | None = None) -> MissionRecord:
        """One mission's closed loop: learning (or evaluating) until the hand-over, then the
        terminal controller until the target or the time limit.  The step records show the
        theta^h of ``theta_of`` (default ``mpc``: a paired rollout shows the theta it is centred
        on, not its perturbed one)."""
        t_start = time.perf_counter()
        self._emit("on_mission_start", index, mission, callbacks=callbacks)
        env = ShipEnv(mission)
        env.reset()
        if exploration is not None:
            exploration.reset()
        mpc.reset()
        term.reset()
        model = self._new_model()
        counts_before = dict(self.update.counts)
        phase = "learn" if learn else "eval"
        steps: list[StepRecord] = []
        stop_step, stop_prediction = None, None
        plan, plan_age = None, 0
        terminated = truncated = False
        s = env.state
        v = model.value(mpc, s, phase, warm_start=None)  # cold: nothing carries over from the last mission
        window = PathwiseWindow(self.update, self.pathwise_window) if learn and self.pathwise else None
        k = 0
        while not (terminated or truncated):
            solves_before = model.num_solves if k else 0  # step 0 counts the first solve too
            update = None
            if phase != "terminal" and v.ok and predicts_target(v, mission):  # learning stops
                stop_step, stop_prediction = k, v.states[..., :2].detach().tolist()
                phase = "terminal"
                if window is not None and window.length:  # the pathwise window ends at the hand-over
                    update = window.close(window.state, mission, terminal=False)
                v = hand_over(term, mpc, model, s, v, self.terminal_weight_scale, self.terminal_position_weights)
            ctrl = term if phase == "terminal" else mpc
            # 1. pi_theta(s_k) from V(s_k); a_k with exploration noise when learning
            pi, source, plan, plan_age = self._act(v, plan, plan_age)
            a = exploration(pi) if (phase == "learn" and exploration is not None) else pi
            # 2. Q_theta(s_k, a_k), with V(s_k)'s model of the current (learners that need it)
            q = model.q_value(mpc, s, a) if phase == "learn" and self.update.needs_q_solve else None
            # 3. the plant: L(s_k, a_k) and s_{k+1}; the observer sees the transition
            _, _, terminated, truncated, info = env.step(a)
            s_next = env.state
            model.observe(s, a, s_next)
            cost = info["cost"]
            # 4-5. V(s_{k+1}) and the learner's step (the TD error and the update, the transition into
            # a batch, or into the window of a windowed learner); else just V(s_{k+1}) for the next action
            if window is not None:  # the critic sees every transition, the terminal phase's too
                update = window.critic_step(mission, s, cost["total"], s_next, terminated, truncated, update)
            if phase == "learn" and window is not None:
                v_next, update = window.step(mpc, model, mission, env, v, source, pi, a, s, s_next, info, terminated,
                                             truncated, update)
            elif phase == "learn":
                v_next, update = self._learning_step(mpc, model, mission, v, q, pi, a, cost["total"], s, s_next,
                                                     terminated, truncated)
            else:
                v_next = None if (terminated or truncated) else model.value(ctrl, s_next, phase)
            self._after_update(update)
            rec = step_record(index, k, mission.dt, phase, s, pi, a, info, v, q, update,
                              mpc if theta_of is None else theta_of,
                              model.num_solves - solves_before, source, record_predictions)
            steps.append(rec)
            self._emit("on_step", rec, callbacks=callbacks)
            s = s_next
            if v_next is not None:
                v = v_next
            k += 1
        if kind == "train":
            self.env_state = env.get_state()
        counts = {key: self.update.counts[key] - counts_before[key] for key in self.update.counts}
        return MissionRecord(
            index=index, kind=kind, mission=mission.to_dict(), steps=steps, final_state=s.tolist(),
            cost=sum(r.cost for r in steps), terminated=bool(terminated), truncated=bool(truncated),
            collisions=sum(int(r.collision) for r in steps), min_clearance=min((r.clearance for r in steps), default=math.inf),
            learning_stop_step=stop_step, stop_prediction=stop_prediction, theta_end=theta_snapshot(mpc.theta),
            solves=dict(model.solves), solve_failures=model.failures, updates=counts if learn else {},
            wall_time=time.perf_counter() - t_start,
        )

    def _paired_mission(self, index: int) -> MissionRecord:
        """SPSA on mission ``index``: its closed loop at theta+ and theta- (learning off, fresh
        MPC copies, so each is a function of its theta and the mission alone), then one step."""
        plus, minus = self.update.perturb()
        base = self.mpc.theta.state_dict()
        recs = []
        for point in (plus, minus):
            mpc = self.mpc.clone({**base, **point})
            recs.append(self._rollout(mpc, mpc.clone(), self.missions[index], index, "train", learn=False,
                                      exploration=None, record_predictions=self.record_predictions,
                                      callbacks=self.callbacks, theta_of=self.mpc))
        before = dict(self.update.counts)
        self._after_update(self.update.learn_pair(recs[0].cost, recs[1].cost))
        rec = recs[0]
        rec.updates = {k: self.update.counts[k] - before[k] for k in self.update.counts}
        rec.theta_end = theta_snapshot(self.mpc.theta)
        own = ("theta_end", "updates", "kind", "number", "wall_time")  # the mission's, or machine time
        rec.paired = {k: v for k, v in recs[1].summary().items() if k not in own}
        rec.wall_time = recs[0].wall_time + recs[1].wall_time
        return rec

#: the former name of :class:`Trainer`
QLearningTrainer = Trainer
