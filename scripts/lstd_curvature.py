"""How large the term LSTD Q-learning drops is: delta grad^2 Q against grad Q grad Q^T.

At learning steps recorded in a run folder (its training missions), the MPC with the run's
*initial* theta solves Q(s_k, a_k) and V(s_k+1) with the run's model of the current (the
observer replayed over the mission's transitions), and grad_theta^2 Q is finite differences of
the envelope gradient grad_theta Q, re-solving at theta +- eps_j e_j warm from the solution at
theta (eps_j = rel * max(|theta_j|, 0.01); forward differences at a zero weight).  Prints one
JSON object: per step |delta|, |grad Q|^2, the spectral norm of delta grad^2 Q and the smallest
eigenvalue of the full curvature; for the batch of all steps, the norms of the mean
Gauss-Newton and full curvatures, the full one's smallest eigenvalue, and the cosine and norm
ratio of the two ridge-Newton directions (H + ridge I)^{-1} g.

    python scripts/lstd_curvature.py RUN [--steps 12] [--rel 1e-4] [--ridge 1e-2] [--json FILE]
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np
import torch
import yaml

from trainers.build import build_missions, build_mpc
from trainers.config import Config, validate_config
from trainers.run_folder import RunFolder
from trainers.trainer import OBSERVERS

from _report import emit_json  # scripts/ is on sys.path when a script runs

DT = torch.float64


def learned(mpc) -> list[torch.Tensor]:
    return [p for p in mpc.theta.parameters() if p.requires_grad]


def grad_q(mpc, s, a, d, warm) -> tuple[object, torch.Tensor]:
    """Q(s, a) and grad_theta Q (flat, the learned parts)."""
    sol = mpc.q_value(s, a, warm_start=warm, disturbance=d)
    if not sol.ok:
        return sol, torch.full((sum(p.numel() for p in learned(mpc)),), math.nan, dtype=DT)
    grads = torch.autograd.grad(sol.value, learned(mpc), allow_unused=True)
    return sol, torch.cat([(torch.zeros_like(p) if g is None else g).reshape(-1) for p, g in zip(learned(mpc), grads)])


def hessian_fd(mpc, s, a, d, base, g0: torch.Tensor, rel: float) -> torch.Tensor:
    """Differences of grad_theta Q, one learned coordinate at a time: central, or forward at a
    coordinate on its bound 0 (a zero weight cannot go negative)."""
    flat = [p.view(-1) for p in learned(mpc)]
    cols = []
    for p in flat:
        for i in range(p.numel()):
            x0 = float(p[i].detach())
            eps = rel * max(abs(x0), 1e-2)
            signs = (1.0, -1.0) if x0 - eps >= 0 else (1.0,)
            out = []
            for sign in signs:
                with torch.no_grad():
                    p[i] = x0 + sign * eps
                out.append(grad_q(mpc, s, a, d, base)[1])
            with torch.no_grad():
                p[i] = x0
            cols.append((out[0] - out[1]) / (2 * eps) if len(out) == 2 else (out[0] - g0) / eps)
    H = torch.stack(cols, dim=1)
    return 0.5 * (H + H.T)


def observer_at(cfg: Config, mpc, states, actions, k):
    """The run's observer after the transitions before step k (None without one)."""
    t = cfg.trainer
    if t.observer == "none" or not t.observe_in_learning:
        return None
    obs = OBSERVERS[t.observer](mpc.vessel, mpc.dt, t.observer_gain)
    for j in range(k):
        obs.update(states[j], actions[j], states[j + 1])
    return obs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--steps", type=int, default=12, help="learning steps, spread over the training missions")
    ap.add_argument("--rel", type=float, default=1e-4, help="relative finite-difference step")
    ap.add_argument("--ridge", type=float, default=1e-2)
    ap.add_argument("--kkt-tol", type=float, default=1e-9, help="the solves' KKT tolerance (finite differences)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    t0 = time.perf_counter()
    cfg = validate_config(yaml.safe_load((args.run / "config.yaml").read_text()))
    cfg.mpc.kkt_tol = args.kkt_tol
    folder = RunFolder(args.run)
    train, _ = build_missions(cfg)
    mpc = build_mpc(cfg, train[0])
    # the learning steps of every recorded training mission, then an even spread of them
    candidates = []
    for m in range(1, cfg.missions + 1):
        arr = folder.read_mission_arrays(m)
        n_learn = int((arr["phase"] == "learn").sum())
        candidates += [(m, k) for k in range(n_learn)]
    picks = [candidates[int(i)] for i in np.linspace(0, len(candidates) - 1, args.steps).round()]
    rows, G, D, HF = [], [], [], []
    for m, k in picks:
        arr = folder.read_mission_arrays(m)
        states = torch.as_tensor(arr["states"], dtype=DT)
        actions = torch.as_tensor(arr["actions"], dtype=DT)
        obs = observer_at(cfg, mpc, states, actions, k)
        ms, d = (states[k], None) if obs is None else (obs.model_state(states[k]), obs.disturbance)
        mpc.reset()
        q, g = grad_q(mpc, ms, actions[k], d, None)
        if obs is not None:
            obs.update(states[k], actions[k], states[k + 1])
        ns, nd = (states[k + 1], None) if obs is None else (obs.model_state(states[k + 1]), obs.disturbance)
        v = mpc.value(ns, warm_start=None, disturbance=nd)
        if not (q.ok and v.ok):
            rows.append({"mission": m, "step": k, "ok": False})
            continue
        delta = cfg.trainer.cost_scale * float(arr["cost"][k]) + float(v.value.detach()) - float(q.value.detach())
        H2 = hessian_fd(mpc, ms, actions[k], d, q, g, args.rel)
        term = delta * H2
        full = torch.outer(g, g) - term
        rows.append({
            "mission": m, "step": k, "ok": True, "delta": delta, "grad_q_sq": float(g @ g),
            "theta_h_grad_norm": float(g[:6].norm()),
            "delta_hess_norm": float(torch.linalg.matrix_norm(term, 2)),
            "full_min_eig": float(torch.linalg.eigvalsh(full)[0]),
        })
        G.append(g), D.append(delta), HF.append(full)
    G, D = torch.stack(G), torch.tensor(D, dtype=DT)
    g_mean = -(G.T @ D) / len(D)
    gn = (G.T @ G) / len(D)
    full = torch.stack(HF).mean(0)
    eye = args.ridge * torch.eye(gn.shape[0], dtype=DT)
    d_gn = torch.linalg.solve(gn + eye, g_mean)
    full_eigs = torch.linalg.eigvalsh(full + eye)
    d_full = torch.linalg.solve(full + eye, g_mean)
    emit_json({
        "run": str(args.run), "steps": rows,
        "batch": {
            "n": len(D), "gauss_newton_norm": float(torch.linalg.matrix_norm(gn, 2)),
            "dropped_term_norm": float(torch.linalg.matrix_norm(gn - full, 2)),
            "full_plus_ridge_min_eig": float(full_eigs[0]),
            "full_direction_descends": bool(float(g_mean @ d_full) > 0),
            "cos_directions": float(d_gn @ d_full / (d_gn.norm() * d_full.norm())),
            "norm_ratio_full_over_gn": float(d_full.norm() / d_gn.norm()),
        },
        "wall_s": time.perf_counter() - t0,
    }, args.json)


if __name__ == "__main__":
    main()
