r"""The experiment's configuration on the file side: YAML and TOML files, ``--set`` overrides,
validation with an error message per invalid field, and ``--print-config``'s commented YAML.
:mod:`trainers.schema` says what a configuration may hold (every field's type, range, default
and description, and why each default is what it is); :mod:`trainers.build` makes the run's
objects from it.

A configuration is a nested mapping read from YAML or TOML (by suffix) over the defaults;
:func:`validate_config` returns the checked :class:`~trainers.schema.Config` (read by attribute:
``cfg.mpc.horizon``) or raises :class:`ConfigError` listing *every* invalid field with its path,
e.g. ``optimizer.lr.theta_h: must be a number > 0, got -1``.  YAML numbers like ``1e-4`` (no
dot) are numbers here, as in YAML 1.2 and TOML.

The schema's names used with a configuration (``Config``, ``tightening_clearance``,
``NUM_SCENARIOS``) are re-exported here, so callers import from one module.
"""

from __future__ import annotations

import copy
import re
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ValidationError

from trainers.schema import NUM_OBSTACLES, NUM_SCENARIOS, Config, Want, _show, tightening_clearance

__all__ = [
    "Config", "ConfigError", "default_config", "validate_config", "load_config", "dump_config",
    "tightening_clearance", "read_config_file", "deep_merge", "parse_override", "field_descriptions",
    "NUM_SCENARIOS", "NUM_OBSTACLES",
]


class ConfigError(ValueError):
    """A configuration value is missing, unknown or out of range (the message names each one)."""


# fields of older configurations (run folders) and what took their place
_REPLACED = {
    "trainer.terminal_position_scale": "by trainer.terminal_position_weights (absolute weights), "
    "together with new cost defaults; configs/quadratic_costs.yaml has the earlier costs",
}


def _field(model: type[BaseModel], loc: Sequence[Any]) -> tuple[type[BaseModel] | None, Any]:
    """(the model holding the field at ``loc``, its FieldInfo), or (model, None) past the leaves."""
    for i, key in enumerate(loc):
        info = model.model_fields.get(str(key))
        if info is None:
            return model, None
        if i == len(loc) - 1:
            return model, info
        ann = info.annotation
        if not (isinstance(ann, type) and issubclass(ann, BaseModel)):
            return model, info
        model = ann
    return model, None


def _message(e: Mapping[str, Any]) -> str:
    loc = [str(x) for x in e["loc"]]
    path = ".".join(loc)
    kind, value = e["type"], e.get("input")
    if kind == "torchship_cross":
        return e["msg"]
    if kind == "extra_forbidden":
        section = _field(Config, loc[:-1])[1].annotation if len(loc) > 1 else Config
        prefix = ".".join(loc[:-1]) + "." if len(loc) > 1 else ""
        hint = f"; {path} was replaced {_REPLACED[path]}" if path in _REPLACED else ""
        return f"{path}: unknown field; allowed: {', '.join(prefix + k for k in section.model_fields)}{hint}"
    if kind in ("model_type", "model_attributes_type", "dict_type"):
        return f"{path or 'config'}: must be a table/mapping, got {type(value).__name__}"
    if kind == "torchship":
        ctx = e["ctx"]
        return f"{path}{ctx['sub']}: {e['msg']}, got {ctx['value']}"
    _, info = _field(Config, loc)
    want = next((m for m in (info.metadata if info is not None else []) if isinstance(m, Want)), None)
    if want is None:
        return f"{path}: {e['msg']}, got {_show(value)}"
    return f"{path}: must be {want.text}, got {_show(value)}" + (f" ({want.hint})" if want.hint else "")


def validate_config(raw: Mapping[str, Any] | Config | None = None) -> Config:
    """``raw`` over the defaults, checked.  A :class:`Config` is checked again (its fields may
    have been assigned since).  Raises :class:`ConfigError` naming every invalid field (one per
    line when there are several)."""
    if isinstance(raw, BaseModel):
        raw = raw.model_dump()
    if raw is not None and not isinstance(raw, Mapping):
        raise ConfigError(f"config: must be a table/mapping, got {type(raw).__name__}")
    try:
        return Config.model_validate(dict(raw or {}))
    except ValidationError as err:
        lines = [_message(e) for e in err.errors()]
    if len(lines) == 1:
        raise ConfigError(lines[0])
    raise ConfigError(f"{len(lines)} invalid configuration fields:\n  " + "\n  ".join(lines))


def default_config() -> Config:
    """Every default (the paper's experiment; :mod:`trainers.schema` gives the reasons)."""
    return validate_config()


class _Loader(yaml.SafeLoader):
    """PyYAML's safe loader with YAML 1.2's floats: ``1e-4`` (no dot) is a number, not a string."""


_Loader.add_implicit_resolver("tag:yaml.org,2002:float",
                              re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
                              list("-+0123456789"))


def load_config(path: str | Path) -> Config:
    """Read a YAML (.yaml/.yml) or TOML (.toml) file and validate it over the defaults."""
    raw = read_config_file(path)
    try:
        return validate_config(raw)
    except ConfigError as err:
        raise ConfigError(f"{path}: {err}") from None


def read_config_file(path: str | Path) -> dict[str, Any]:
    """The raw (unvalidated, not merged over the defaults) table of a YAML or TOML file."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".toml", ".yaml", ".yml"):
        raise ConfigError(f"{path}: config files must end in .toml, .yaml or .yml")
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such configuration file") from None
    except OSError as err:
        raise ConfigError(f"{path}: cannot be read ({err.strerror})") from None
    if suffix == ".toml":
        if sys.version_info >= (3, 11):
            import tomllib
        else:  # pragma: no cover
            import tomli as tomllib
        try:
            raw = tomllib.loads(text)
        except tomllib.TOMLDecodeError as err:
            raise ConfigError(f"{path}: invalid TOML: {err}") from None
    else:
        try:
            raw = yaml.load(text, Loader=_Loader) or {}
        except yaml.YAMLError as err:
            raise ConfigError(f"{path}: invalid YAML: {err}") from None
    if not isinstance(raw, Mapping):
        raise ConfigError(f"{path}: must hold a table/mapping of fields, got {type(raw).__name__}")
    return raw


def dump_config(cfg: Config | Mapping[str, Any], comments: bool = False) -> str:
    """YAML text of a configuration (valid input for ``--config``); with ``comments`` each key
    of the schema ends in ``# its description`` (:func:`field_descriptions`)."""
    class Dumper(yaml.SafeDumper):
        pass

    # tables in block style, lists (vectors, weight rows) inline: one key per line
    Dumper.add_representer(list, lambda d, v: d.represent_sequence("tag:yaml.org,2002:seq", v, flow_style=True))
    header = "# torchship-train configuration (YAML; TOML with the same tables works too)\n"
    text = yaml.dump(_plain(cfg), Dumper=Dumper, sort_keys=False, default_flow_style=False, width=1000)
    return header + (_commented(text, field_descriptions()) if comments else text)


def field_descriptions(model: type[BaseModel] = None, prefix: str = "") -> dict[str, str]:
    """Every field's dotted path (``mpc.horizon``) and its description (its docstring in the schema)."""
    out: dict[str, str] = {}
    for name, field in (model or Config).model_fields.items():
        path = f"{prefix}{name}"
        out[path] = field.description or ""
        if isinstance(field.annotation, type) and issubclass(field.annotation, BaseModel):
            out.update(field_descriptions(field.annotation, f"{path}."))
    return out


def _commented(text: str, descriptions: Mapping[str, str]) -> str:
    """``key: value  # description`` on each line of block-style YAML whose key path is a field."""
    lines, path = [], []
    for line in text.splitlines():
        m = re.match(r"^( *)([A-Za-z_]\w*):", line)
        if m:
            depth = len(m.group(1)) // 2
            path = [*path[:depth], m.group(2)]
            note = descriptions.get(".".join(path))
            if note:
                line = f"{line}  # {note}"
        lines.append(line)
    return "\n".join(lines) + "\n"


def _plain(cfg: Config | Mapping[str, Any]) -> dict[str, Any]:
    """A configuration as the nested dict of its fields (what files, checkpoints and overrides hold)."""
    return cfg.model_dump() if isinstance(cfg, BaseModel) else dict(cfg)


def deep_merge(base: Config | Mapping[str, Any], override: Mapping[str, Any]) -> dict[str, Any]:
    """A copy of ``base`` (a table, or a :class:`Config` as its table) with ``override``'s
    entries (recursively for tables); :func:`validate_config` makes it a Config again."""
    out = copy.deepcopy(_plain(base))
    for k, v in override.items():
        out[k] = deep_merge(out[k], v) if isinstance(v, Mapping) and isinstance(out.get(k), Mapping) else v
    return out


def parse_override(text: str) -> dict[str, Any]:
    """``"a.b.c=value"`` as the nested table ``{"a": {"b": {"c": value}}}``, the value read as
    YAML (as in a config file: ``1e-3`` and ``[0.5, 1.0]`` are numbers, ``none`` a string), to
    :func:`deep_merge` over a configuration.  Raises :class:`ConfigError` without ``=`` or a key."""
    key, sep, value = text.partition("=")
    parts = key.strip().split(".")
    if not sep or not all(parts):
        raise ConfigError(f"{text!r}: an override is key=value with a dotted key, e.g. mpc.horizon=8")
    try:
        out: Any = yaml.load(value, Loader=_Loader)
    except yaml.YAMLError as err:
        raise ConfigError(f"{text!r}: the value is not valid YAML ({err})") from None
    for part in reversed(parts):
        out = {part: out}
    return out


# the builders' old home: ``from trainers.config import build_trainer`` keeps working (imported
# on use, as trainers.build imports this module)
_BUILDERS = ("mission_seeds", "build_missions", "build_mpc", "experiment_mpc", "build_optimizer", "build_scheduler",
             "build_update", "build_exploration", "build_trainer")


def __getattr__(name: str) -> Any:
    if name in _BUILDERS:
        from trainers import build

        return getattr(build, name)
    raise AttributeError(f"module 'trainers.config' has no attribute {name!r}")
