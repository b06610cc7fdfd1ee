"""The named configurations in configs/: each is valid and changes only what its header says."""

from pathlib import Path

import pytest

from trainers.config import Config, default_config, load_config

CONFIGS = sorted((Path(__file__).resolve().parents[1] / "configs").glob("*.yaml"))


def _changed(cfg: Config | dict, base: Config | dict, prefix: str = "") -> set[str]:
    """The dotted paths where cfg differs from base."""
    cfg, base = (c.model_dump() if isinstance(c, Config) else c for c in (cfg, base))
    out = set()
    for k, v in cfg.items():
        path = f"{prefix}{k}"
        if k not in base:
            out.add(path)
        elif isinstance(v, dict):
            out |= _changed(v, base[k], path + ".")
        elif v != base[k]:
            out.add(path)
    return out


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_every_named_configuration_is_valid(path):
    cfg = load_config(path)
    assert _changed(cfg, default_config()), f"{path.name} is the default configuration"


def test_the_three_starts_differ_from_the_default_in_their_fields_only():
    default = default_config()
    assert default.theta.theta_h == 3.0 and default.trainer.observe_in_learning
    root = CONFIGS[0].parent
    assert _changed(load_config(root / "tuned.yaml"), default) == {"theta.theta_h"}
    assert _changed(load_config(root / "rmpc.yaml"), default) == {"theta.theta_h", "trainer.observe_in_learning"}


def test_the_spsa_configuration_changes_only_the_learning_from_the_default_start():
    """configs/spsa.yaml starts where the default does (its evaluation of the initial theta is
    the default's, so the oracle's J(theta_0) applies) and changes the learner and its budget."""
    changed = _changed(load_config(CONFIGS[0].parent / "spsa.yaml"), default_config())
    assert not any(p.startswith(("theta.", "mpc.", "mission.", "evaluation.")) for p in changed), changed
    assert {"trainer.method", "missions", "optimizer.schedule.kind"} <= changed


@pytest.mark.parametrize("name", ["q.yaml", "q-theta-h-only.yaml", "q-theta-h-only-pessimistic.yaml"])
def test_the_q_learning_configurations_start_where_the_default_does(name):
    """The paper's procedure (and its two theta^h-only settings) from the default start: the same
    MPC, missions and evaluation, only the learner, its optimiser and exploration differ."""
    changed = _changed(load_config(CONFIGS[0].parent / name), default_config())
    allowed = ("optimizer.", "exploration.", "trainer.method", "theta.learn", "theta.terminal_distance_weights")
    assert all(p.startswith(allowed) for p in changed), changed
    cfg = load_config(CONFIGS[0].parent / name)
    assert cfg.trainer.method == "q" and cfg.optimizer.name == "sgd"
    assert cfg.exploration.kind == "gaussian" and cfg.optimizer.schedule["kind"] == "constant"
