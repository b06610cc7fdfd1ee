r"""The closed-loop evaluation's statistics: the paired improvement of a learned theta.

Kept apart from :mod:`torchship.plotting` (figure f draws these numbers) so that computing a
run's summary does not load matplotlib.

.. math::

    I = 1 - \frac{\bar J_{final}}{\bar J_{initial}},\qquad
    I_m = 1 - \frac{J_{final,m}}{J_{initial,m}}

over the same evaluation missions m under both thetas (J the closed-loop cost of eq. L summed
over a mission: lower is better, I > 0 means the learned theta is cheaper).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = ["paired_improvement"]


def paired_improvement(initial: Sequence[float], final: Sequence[float], n_boot: int = 10_000,
                       level: float = 0.95, seed: int = 0) -> dict[str, Any]:
    """The evaluation's headline numbers, mission by mission (the same missions under both thetas).

    Returns ``improvement_mean`` = 1 - mean J_final / mean J_initial (the summary's
    ``improvement_eval``, the headline: J is a cost, > 0 means the final theta is cheaper),
    ``ci`` = its percentile bootstrap interval at ``level`` (missions resampled in pairs with
    replacement, ``n_boot`` times, a fixed seed: the summary's ``improvement_eval_ci95``),
    ``paired`` = 1 - J_final / J_initial per mission and ``median`` their median
    (``improvement_eval_median``).
    """
    ji, jf = np.asarray(initial, dtype=float), np.asarray(final, dtype=float)
    if ji.shape != jf.shape or ji.ndim != 1 or len(ji) == 0:
        raise ValueError(f"initial and final must be equally long 1-D sequences, got {ji.shape} and {jf.shape}")
    paired = 1.0 - jf / ji
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(paired), size=(n_boot, len(paired)))
    boot = 1.0 - jf[idx].mean(axis=1) / ji[idx].mean(axis=1)
    alpha = 0.5 * (1.0 - level)
    return {"improvement_mean": float(1.0 - jf.mean() / ji.mean()), "paired": paired,
            "median": float(np.median(paired)),
            "ci": (float(np.quantile(boot, alpha)), float(np.quantile(boot, 1.0 - alpha))),
            "level": level, "n": len(paired), "mean_initial": float(ji.mean()), "mean_final": float(jf.mean())}
