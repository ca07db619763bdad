"""One sample of a large critic's law: the corrector in its predictor's space, or in its own.

    python -m benchmarks.critic_law
    python -m benchmarks.critic_law --n 16 32 --compiled

The critic law of an ``n``-state quadratic critic (``l = n(n+1)/2`` weights,
``Gamma2 = 1e3``, ``dt = 1e-3``, the Krylov step) takes one sample the way the
online loop does (:class:`torchadp.runtime.step.OnlineStep`): a predictor, then a
corrector at a new sample a little away from the predictor's. Two schemes, each
timed on the same ``P`` (a fixed random one, its spectrum over six decades):

* ``widened``: :meth:`ParameterEstimationError.predictor_corrector`, the
  corrector in the predictor's Krylov space widened by the new sample
  (:func:`torchadp.optim.pee.krylov_correction`), what the loop runs;
* ``own``: :meth:`~ParameterEstimationError.prediction_function`, then
  :meth:`~ParameterEstimationError.interval_function`, the corrector in a
  Krylov space of its own.

Prints each scheme's microseconds a sample (median of seven rounds, torch on
one thread), eagerly and, with ``--compiled``, as one ``torch.compile`` graph
(inductor's C++, about a minute to build each), and the products with ``P``
each makes. A figure, not a test: the numbers depend on the machine and its load.
"""

from __future__ import annotations

import argparse
import time

import torch

import torchadp as ta
from torchadp.optim import pee


def schemes(law: ta.ParameterEstimationError, dt: float) -> dict:
    """``{name: f(state, sample, move, W) -> W}``: a predictor at ``sample``, then a corrector
    at the sample the predicted weights give, here ``sample + move [W, 0]``."""
    predict, correct = law.predictor_corrector(dt)
    predict_alone, step = law.prediction_function(dt), law.interval_function(dt)

    def corrected_sample(sample, move, W_next):
        return sample + move * torch.nn.functional.pad(W_next, (0, 1))

    def widened(state, sample, move, W):
        W_next, prediction = predict(state, sample, W)
        return correct(state, corrected_sample(sample, move, W_next), W, True, prediction)[1]

    def own(state, sample, move, W):
        W_next = predict_alone(state, sample, W)
        return step(state, corrected_sample(sample, move, W_next), W)[1]
    return {"widened": widened, "own": own}


def products(law: ta.ParameterEstimationError) -> dict:
    """The products with ``P`` (its passes over memory) each scheme makes a sample."""
    dim = law.param_groups[0]["krylov_dim"]
    predictor = min(dim, pee.PREDICTOR_KRYLOV_DIM) + 1  # its residual and its Krylov space
    return {"widened": predictor + pee.CORRECTOR_DEPTH, "own": predictor + dim + 1}


def problem(n: int, seed: int = 0) -> tuple:
    """``(law, state, sample, move, W)`` of an ``n``-state critic, float64."""
    g = torch.Generator().manual_seed(seed)
    f64 = {"dtype": torch.float64}
    p = n * (n + 1) // 2
    W = 0.1 * torch.randn(1, p, generator=g, **f64)
    law = ta.ParameterEstimationError([W], gain=1e3, ell=1.0, krylov_dim="auto")
    if law.param_groups[0]["krylov_dim"] is None:
        raise SystemExit(f"n = {n}: l = {p} takes the dense step (Krylov above "
                         f"{pee.KRYLOV_ABOVE} weights)")
    phi = torch.randn(1, p, 3 * p, generator=g, **f64) * torch.logspace(0, -3, 3 * p, **f64)
    state = {"PQ": torch.cat([phi @ phi.mT, torch.randn(1, p, 1, generator=g, **f64)], -1),
             "sample": torch.randn(1, p + 1, generator=g, **f64)}
    sample = torch.randn(1, p + 1, generator=g, **f64)
    return law, state, sample, torch.tensor(1e-3, **f64), W


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.critic_law",
                                     description=__doc__.split("\n")[0])
    parser.add_argument("--n", type=int, nargs="+", default=[32],
                        help="state dimensions (l > 160 weights: n >= 18)")
    parser.add_argument("--compiled", action="store_true",
                        help="also as compiled graphs (a minute or so to build each)")
    parser.add_argument("--calls", type=int, default=50, help="samples a round")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    for n in args.n:
        law, *inputs = problem(n)
        variants = {}
        for name, f in schemes(law, 1e-3).items():
            variants[f"{name}, eager"] = f
            if args.compiled:
                variants[f"{name}, compiled"] = torch.compile(f, fullgraph=True,
                                                              options={"cpp_wrapper": True})
        for f in variants.values():  # builds, then warm
            f(*inputs)
        times = {name: [] for name in variants}
        for _ in range(7):  # rounds alternated: the machine's load falls on all alike
            for name, f in variants.items():
                start = time.perf_counter()
                for _ in range(args.calls):
                    f(*inputs)
                times[name].append((time.perf_counter() - start) / args.calls * 1e6)
        count = products(law)
        print(f"n = {n} (l = {law.estimate.shape[1]}):")
        for name, values in times.items():
            print(f"  {name:18s} {sorted(values)[3]:9.1f} us a sample, "
                  f"{count[name.split(',')[0]]} products with P")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
