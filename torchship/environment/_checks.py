"""Input validation shared by the environment modules (not public API).

Every public entry point converts user input once, here, so that an error message always names
the argument that was wrong; the inner math then runs on clean float64 tensors.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import Tensor

DTYPE = torch.float64

__all__ = [
    "DTYPE",
    "is_transformed",
    "as_tensor",
    "as_vector",
    "as_float",
    "as_int",
    "as_pair",
    "as_generator",
    "check_keys",
]


def is_transformed(t: Tensor) -> bool:
    """True under torch.func (vmap/grad): data-dependent checks cannot run there.

    The vessel's RK4 Jacobian differentiates the plant with ``torch.func``, which calls the
    current field with wrapped tensors; user input always arrives as plain tensors.
    """
    return torch._C._functorch.is_functorch_wrapped_tensor(t)


def as_tensor(value: object, name: str, last: int | None) -> Tensor:
    """float64 tensor of shape [..., last] (any shape if ``last`` is None), finite."""
    try:
        t = value if isinstance(value, Tensor) else torch.as_tensor(value, dtype=DTYPE)
    except (TypeError, ValueError, RuntimeError) as err:
        raise ValueError(f"{name} must be a numeric array, got {value!r}") from err
    if t.dtype != DTYPE:
        if t.is_complex() or t.dtype == torch.bool:
            raise ValueError(f"{name} must be real-valued, got dtype {t.dtype}")
        t = t.to(DTYPE)
    if last is not None and (t.ndim == 0 or t.shape[-1] != last):
        raise ValueError(f"{name} must have shape [..., {last}], got {tuple(t.shape)}")
    if not is_transformed(t) and not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name} contains NaN or inf")
    return t


def as_vector(value: object, name: str, size: int | None = None) -> Tensor:
    """A detached copy as a float64 1-D tensor (of ``size`` entries if given), finite."""
    t = as_tensor(value, name, None)
    if t.ndim != 1 or (size is not None and t.shape[0] != size):
        want = f"({size},)" if size is not None else "(n,)"
        raise ValueError(f"{name} must have shape {want}, got {tuple(t.shape)}")
    # a copy: the caller's tensor may change later, a config must not
    return t.detach().clone()


def as_float(value: object, name: str, *, low: float | None = None, strict: bool = False,
             high: float | None = None) -> float:
    """A finite Python float, optionally >= low (> low if ``strict``) and <= high."""
    if isinstance(value, Tensor) and value.numel() == 1 and value.is_floating_point():
        value = value.item()
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{name} must be a real number, got {value!r}")
    x = float(value)
    if not math.isfinite(x):
        raise ValueError(f"{name} must be finite, got {x!r}")
    if low is not None and (x <= low if strict else x < low):
        raise ValueError(f"{name} must be {'>' if strict else '>='} {low}, got {x!r}")
    if high is not None and x > high:
        raise ValueError(f"{name} must be <= {high}, got {x!r}")
    return x


def as_int(value: object, name: str, *, low: int | None = None) -> int:
    """A Python int (bool refused), optionally >= low."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    x = int(value)
    if low is not None and x < low:
        raise ValueError(f"{name} must be >= {low}, got {x}")
    return x


def as_pair(value: object, name: str, *, low: float | None = None, strict: bool = False) -> tuple[float, float]:
    """(lo, hi) with lo <= hi, both finite (and >= low / > low)."""
    if not isinstance(value, Sequence) or isinstance(value, str) or len(value) != 2:
        raise ValueError(f"{name} must be a pair (low, high), got {value!r}")
    lo = as_float(value[0], f"{name}[0]", low=low, strict=strict)
    hi = as_float(value[1], f"{name}[1]", low=low, strict=strict)
    if lo > hi:
        raise ValueError(f"{name} must satisfy low <= high, got {value!r}")
    return lo, hi


def as_generator(generator_or_seed: torch.Generator | int, name: str = "generator_or_seed") -> torch.Generator:
    """A torch.Generator: the one given (it is advanced), or a new one seeded with the int."""
    if isinstance(generator_or_seed, torch.Generator):
        return generator_or_seed
    seed = as_int(generator_or_seed, name, low=0)
    return torch.Generator().manual_seed(seed)


def check_keys(data: Mapping[str, Any], keys: set[str], what: str) -> None:
    """A from_dict guard: exactly ``keys``, naming the missing or unknown ones."""
    if not isinstance(data, Mapping):
        raise ValueError(f"{what} data must be a mapping, got {type(data).__name__}")
    missing, unknown = keys - set(data), set(data) - keys
    if missing or unknown:
        raise ValueError(f"{what} data: missing keys {sorted(missing)}, unknown keys {sorted(unknown)}")
