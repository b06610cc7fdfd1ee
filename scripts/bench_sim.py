"""Time the Cybership II simulator and its Jacobians (what the MPC linearises per SQP iteration).

For batch 1 and batch 60 (3 scenarios x 20 stages) it measures ``dynamics``, ``step`` (RK4,
dt = 0.5 s) and its torch.func Jacobians ``vmap(jacrev(step))`` (``step_jacobian``) and
``vmap(jacfwd(step))`` in the same process.  Then the SQP's numpy path: ``step_np`` and
``step_derivatives_np`` (Jacobian only, and with the multiplier-weighted Hessian), compiled row
kernels, with their max abs differences against torch.func's derivatives of ``step``.  Prints
one JSON object (ms: median, p10, p90).

    python scripts/bench_sim.py [--repeats 200] [--threads N] [--json FILE]
"""

from __future__ import annotations

import argparse
import os
import platform
import time
import warnings

import numpy as np
import torch

from torchship.vessel import CyberShip2

from _report import emit_json  # scripts/ is on sys.path when a script runs

DT = 0.5  # the paper's sampling time
BATCHES = {"batch_1": 1, "batch_60": 60}  # 60 = 3 scenarios x 20 stages


def time_ms(fn, repeats: int, warmup: int = 10) -> dict[str, float]:
    """Run fn warmup times, then time it repeats times: median, p10, p90 in ms."""
    for _ in range(warmup):
        fn()
    times = np.empty(repeats)
    for i in range(repeats):
        t0 = time.perf_counter()
        fn()
        times[i] = time.perf_counter() - t0
    p10, med, p90 = np.percentile(times * 1e3, [10, 50, 90])
    return {"median": float(med), "p10": float(p10), "p90": float(p90)}


def inputs(n: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """n realistic (state, thrust) pairs: moving ship, thrust within the paper's bounds."""
    g = torch.Generator().manual_seed(seed)
    lo = torch.tensor([-5.0, -5.0, -3.1, 0.2, -0.3, -0.3], dtype=torch.float64)
    hi = torch.tensor([5.0, 5.0, 3.1, 1.2, 0.3, 0.3], dtype=torch.float64)
    s = lo + (hi - lo) * torch.rand(n, 6, generator=g, dtype=torch.float64)
    a_lo = torch.tensor([-2.0, 0.0, 0.0], dtype=torch.float64)
    a_hi = torch.tensor([2.0, 8.0, 8.0], dtype=torch.float64)
    a = a_lo + (a_hi - a_lo) * torch.rand(n, 3, generator=g, dtype=torch.float64)
    return s, a


def bench(ship: CyberShip2, n: int, repeats: int) -> dict:
    s, a = inputs(n)
    step = lambda s_, a_: ship.step(s_, a_, DT)  # noqa: E731
    jacrev = torch.func.vmap(torch.func.jacrev(step, argnums=(0, 1)))
    jacfwd = torch.func.vmap(torch.func.jacfwd(step, argnums=(0, 1)))
    return {
        "ms": {
            "dynamics": time_ms(lambda: ship.dynamics(s, a), repeats),
            "step": time_ms(lambda: step(s, a), repeats),
            "vmap_jacrev_step": time_ms(lambda: jacrev(s, a), repeats),
            "vmap_jacfwd_step": time_ms(lambda: jacfwd(s, a), repeats),
        },
        "numpy_path": bench_numpy(ship, s, a, repeats),
    }


def bench_numpy(ship: CyberShip2, s: torch.Tensor, a: torch.Tensor, repeats: int) -> dict:
    """The SQP's numpy calls (compiled kernels), and their differences from torch.func's derivatives."""
    w = torch.from_numpy(np.random.default_rng(1).standard_normal(tuple(s.shape)))

    def weighted(z, wk):
        return (wk * ship.step(z[:6], z[6:], DT)).sum()

    A, B = torch.func.vmap(torch.func.jacrev(lambda s_, a_: ship.step(s_, a_, DT), argnums=(0, 1)))(s, a)
    H = torch.func.vmap(torch.func.hessian(weighted))(torch.cat((s, a), dim=1), w)
    ref = (ship.step(s, a, DT), A, B, H)
    sn, an, wn = s.numpy(), a.numpy(), w.numpy()
    got = ship.step_derivatives_np(sn, an, DT, wn)
    return {
        "ms": {
            "step_np": time_ms(lambda: ship.step_np(sn, an, DT), repeats),
            "step_derivatives_np_jacobian": time_ms(lambda: ship.step_derivatives_np(sn, an, DT), repeats),
            "step_derivatives_np_hessian": time_ms(lambda: ship.step_derivatives_np(sn, an, DT, wn), repeats),
        },
        "max_abs_diff_kernel_vs_torch_func": {
            "step": float(np.abs(ship.step_np(sn, an, DT) - ref[0].numpy()).max()),
            **{name: float(np.abs(g - r.numpy()).max()) for name, g, r in zip(("next", "A", "B", "H"), got, ref)},
        },
    }


def bench_plant(ship: CyberShip2, repeats: int) -> dict:
    """The environment's step of the plant: 10 RK4 substeps with the RBF current of
    ``Mission.paper(0)`` at every stage and a wind force, torch against the compiled kernel."""
    from torchship.environment import Mission

    mission = Mission.paper(0)
    field, rbf = mission.current, mission.current.rbf_arrays()
    s = torch.tensor([12.0, 3.0, 0.3, 0.8, 0.05, 0.02], dtype=torch.float64)
    a, w = torch.tensor([0.5, 6.0, 7.0], dtype=torch.float64), torch.tensor([0.1, -0.2, 0.05], dtype=torch.float64)
    kw = dict(substeps=mission.substeps)
    ref = ship.step(s, a, DT, current=field, tau_wind=w, **kw)
    got = ship.plant_step_np(s.numpy(), a.numpy(), DT, current_rbf=rbf, tau_wind=w.numpy(), **kw)
    return {
        "substeps": mission.substeps,
        "ms": {
            "step_torch": time_ms(lambda: ship.step(s, a, DT, current=field, tau_wind=w, **kw), max(1, repeats // 4)),
            "plant_step_np": time_ms(lambda: ship.plant_step_np(s.numpy(), a.numpy(), DT, current_rbf=rbf,
                                                                tau_wind=w.numpy(), **kw), repeats),
        },
        "max_abs_diff_kernel_vs_torch": float(np.abs(got - ref.numpy()).max()),
    }


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=200, help="timed calls per measurement")
    ap.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    ap.add_argument("--json", metavar="FILE", default=None, help="also write the JSON here")
    args = ap.parse_args(argv)
    if args.repeats < 1:
        ap.error("--repeats must be >= 1")
    if args.threads is not None:
        if args.threads < 1:
            ap.error("--threads must be >= 1")
        torch.set_num_threads(args.threads)
    # jacfwd loads torch's JVP decompositions, which call the deprecated torch.jit.script
    warnings.filterwarnings("ignore", message="`torch.jit.script` is deprecated")

    ship = CyberShip2()
    result = {
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(),
            "python": platform.python_version(),
        },
        "dt": DT,
        "repeats": args.repeats,
        **{name: bench(ship, n, args.repeats) for name, n in BATCHES.items()},
        "plant": bench_plant(ship, args.repeats),
    }
    emit_json(result, args.json)
    return result


if __name__ == "__main__":
    main()
