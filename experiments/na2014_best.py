"""The best policy in the paper's critic basis for plant (42): ``W_best = argmin J(W)``.

    python -m experiments.na2014_best --out runs/na2014-best

``J(W)`` is ``models.na2014.policy_cost``: the true plant with the exact
steady-state control and the feedback of ``W``, from 64 starting errors
(radii 0.1 and 0.5, 8 directions, 4 phases of the reference), 10 s each,
normalised by ``|e0|^2``. ``W1`` does not act on the control, so the search
is over ``(W2, W3)``, by L-BFGS (strong-Wolfe line search) on the autograd
gradient through the RK4 integration, from ``W(0) = [1, 1, 1]``; ``W_best``
is reported with ``W1 = 0.5`` (the paper's value; any value is as good).
Prints ``J`` and the HJB residual (the Hamiltonian of (32) at the starts,
rms) of ``W_best``, ``W(0)`` and the paper's ``W*``, and writes them to
``OUT/best.json``. ``models/na2014.py`` records the result as ``W_BEST``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

from models import na2014 as model

from ._cli import Parser


def hjb_residual(W) -> float:
    """rms over the starts of ``grad V(e) e' + e^T Q e + ue^T R ue`` for ``V = W^T Phi(e)``."""
    W = torch.as_tensor(W, dtype=torch.float64)
    e0, t0 = model.starts()
    xd, xd_dot = model.reference(t0)
    x = xd + e0
    ue = -(W[1] * e0[:, 0] + 2 * W[2] * e0[:, 1])
    C = torch.tensor(model.C_TRUE, dtype=torch.float64)
    A = torch.tensor(model.A, dtype=torch.float64)
    us = (xd_dot - xd @ A.T - model._f(xd) @ C)[:, 1] / 2
    e_dot = model.dynamics(x, (us + ue)[:, None]) - xd_dot
    dV = torch.stack([2 * W[0] * e0[:, 0] + W[1] * e0[:, 1],
                      W[1] * e0[:, 0] + 2 * W[2] * e0[:, 1]], -1)
    H = (dV * e_dot).sum(-1) + (e0 * e0).sum(-1) + ue * ue
    return float(H.pow(2).mean().sqrt())


def best_weights(start=(1.0, 1.0, 1.0), iterations: int = 50) -> tuple[list, float, float]:
    """``(W_best, J(W_best), |dJ/dW|)`` by L-BFGS over ``(W2, W3)`` from ``start``."""
    w = torch.tensor(start[1:], dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([w], lr=1.0, max_iter=iterations, tolerance_grad=1e-10,
                            tolerance_change=1e-14, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        J, _ = model.policy_cost(torch.cat([torch.tensor([0.5], dtype=w.dtype), w]))
        J.backward()
        return J

    opt.step(closure)
    W = torch.cat([torch.tensor([0.5], dtype=w.dtype), w.detach()])
    W_req = W.clone().requires_grad_(True)
    J, _ = model.policy_cost(W_req)
    (grad,) = torch.autograd.grad(J, W_req)
    return W.tolist(), float(J.detach()), float(grad.norm())


def main(argv=None) -> int:
    parser = Parser(prog="python -m experiments.na2014_best", description=__doc__.split("\n")[0],
                    formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--out", default="runs/na2014-best", help="output directory")
    args = parser.parse_args(argv)
    W_best, J_best, grad = best_weights()
    rows = {"W_best": W_best, "W(0)": [1.0, 1.0, 1.0], "W_paper": model.W_STAR}
    result = {"J": {}, "hjb_residual_rms": {}, "W_best": W_best, "grad_norm_at_W_best": grad,
              "starts": "radii 0.1, 0.5 x 8 directions x 4 phases; 10 s; normalised by |e0|^2"}
    print("J(W) on plant (42), 64 starts, 10 s, normalised by |e0|^2 (W1 does not act)")
    for name, W in rows.items():
        J, ok = model.policy_cost(torch.tensor(W))
        result["J"][name] = float(J)
        result["hjb_residual_rms"][name] = hjb_residual(W)
        print(f"  {name:8s} {[round(w, 4) for w in W]}: J = {float(J):.4f}, HJB residual (rms) "
              f"{result['hjb_residual_rms'][name]:.3g}{'' if ok else ' (not admissible)'}")
    print(f"  |dJ/dW| at W_best: {grad:.2e}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "best.json").write_text(json.dumps(result, indent=2))
    print(f"wrote {out / 'best.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
