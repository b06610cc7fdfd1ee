"""The named configurations in configs/: each is valid and changes only what its header says."""

from pathlib import Path

import pytest

from trainers.config import default_config, load_config

CONFIGS = sorted((Path(__file__).resolve().parents[1] / "configs").glob("*.yaml"))


def _changed(cfg: dict, base: dict, prefix: str = "") -> set[str]:
    """The dotted paths where cfg differs from base."""
    out = set()
    for k, v in cfg.items():
        path = f"{prefix}{k}"
        if isinstance(v, dict):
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
    assert default["theta"]["theta_h"] == 3.0 and default["trainer"]["observe_in_learning"]
    root = CONFIGS[0].parent
    assert _changed(load_config(root / "tuned.yaml"), default) == {"theta.theta_h"}
    assert _changed(load_config(root / "rmpc.yaml"), default) == {"theta.theta_h", "trainer.observe_in_learning"}


def test_the_spsa_configuration_changes_only_the_learning_from_the_default_start():
    """configs/spsa.yaml starts where the default does (its evaluation of the initial theta is
    the default's, so the oracle's J(theta_0) applies) and changes the learner and its budget."""
    changed = _changed(load_config(CONFIGS[0].parent / "spsa.yaml"), default_config())
    assert not any(p.startswith(("theta.", "mpc.", "mission.", "evaluation.")) for p in changed), changed
    assert {"trainer.method", "missions", "optimizer.name"} <= changed
