r"""The improvement's objective and its gradient for any controller: a packaged RK4 step and its adjoint.

Where the forward sensitivities (:mod:`.sensitivity`) do not serve (an input
gain ``g(x)`` of the state, a learnt ``B_hat``, a critic basis that is not
quadratic), :func:`~torchadp.improvement.rollout.closed_loop_cost` is
differentiated by autograd: at 256 starts and a 264-feature regressor, 0.8 s
an evaluation here, most of it torch's per-operation overhead. Here one RK4
step of the rollouts, and its vector-Jacobian product (``torch.func.vjp``,
traced to aten operations by ``make_fx``: ``torch.export`` cannot take the
transform), are each built into a package (:mod:`torchadp.aot`). An
evaluation runs the step forward from the starts, keeping each step's state,
then the adjoint backwards from the end:

.. math::
    \bar x_k = \bar x_{k+1} \frac{\partial x_{k+1}}{\partial x_k}
             + \bar c\, \frac{\partial c_{k+1}}{\partial x_k}, \qquad
    \frac{\partial J}{\partial W} = \sum_k \bar x_{k+1} \frac{\partial x_{k+1}}{\partial W}
             + \bar c\, \frac{\partial c_{k+1}}{\partial W},

with ``x_bar_K = 0`` (the cost does not read the final state) and ``c_bar``
each rollout's weight in ``J``, ``1 / (S |e0|^2)``. It is the gradient
autograd gives, by the same operations (a test holds them to 1e-10).
"""

from __future__ import annotations

import functools

import torch

from ..compile import packages as aot
from ..utils import threads as _threads
from . import stages


def step_functions(controller, S: int, dt: float):
    """``(forward, backward)``: one RK4 step of the identified model's rollouts, and its adjoint.

    ``forward(x, cost, W, C_inner, xd, us, *learnt) -> (x, cost)`` for
    ``R`` runs of ``S`` rollouts: ``x (R S, n)``, ``cost (R S,)``, ``W (R, l)``,
    ``C_inner (R, F, n)`` the weights of the regressor's inner features
    (:func:`~torchadp.improvement.stages.identified_model`), ``xd (3, R S, n)``,
    ``us (3, R S, m)`` the step's stage tables, and, where the identifier learns
    its input matrix, ``learnt (R S, n, m)``.
    ``backward(x, W, C_inner, xd, us, x_bar, c_bar, *learnt) -> (x_bar, W_bar)``:
    the cotangents of the step's start state and of ``W`` for those ``x_bar (R
    S, n)``, ``c_bar (R S,)`` of its end.
    """
    ident, critic = controller.identifier, controller.critic
    inner, _ = ident.regressor.linear_map()

    def forward(x, cost, W, C_inner, xd, us, *learnt):
        learnt = learnt[0] if learnt else None
        model = stages.inner_model(ident, inner, C_inner, S, learnt)
        rate = stages.rollout_rate(controller, model,
                                    stages.value_gradient(critic.basis, W, S), learnt)
        return stages.rollout_step(rate, x, cost, dt, xd, us)

    def backward(x, W, C_inner, xd, us, x_bar, c_bar, *learnt):
        def step(x, W):
            return forward(x, torch.zeros_like(c_bar), W, C_inner, xd, us, *learnt)

        return torch.func.vjp(step, x, W)[1]((x_bar, c_bar))

    for graph in (forward, backward):
        graph.aten_graph = _traced(graph)
    return forward, backward


def _traced(graph):
    """What the package's export takes of ``graph`` (:func:`torchadp.aot.export`): its aten
    operations as ``make_fx`` traces them, eagerly (the bases' eager forms, their products
    the library's), the backward's and the forward's alike."""
    def aten_graph(*args):
        from torch.fx.experimental.proxy_tensor import make_fx

        return make_fx(graph)(*args)

    return aten_graph


class Adjoint:
    """The objective and its gradient by :func:`step_functions`, packaged per input shape.

    The same interface as :class:`.sensitivity.Packaged`: :meth:`split` makes
    an evaluation's ``W``-free inputs once for all its BFGS iterations,
    ``__call__(W, tiles)`` gives ``(J, stable, dJ/dW)`` per run, or None
    where packages are off or could not be built, and (``wait=False``) while
    they are built in a background process: the caller differentiates by
    autograd then. Each run's ``S`` starts are split into ``threads`` equal
    blocks, tiles evaluated at once in as many threads (the packages' C++
    releases the GIL) and added up: ``threads`` must divide ``S``.
    """

    def __init__(self, controller, S: int, dt: float, decay: float, threads: int = 1,
                 wait: bool = True):
        if S % threads:
            raise ValueError(f"threads must divide the starts ({S}), got {threads}")
        self.controller, self.S, self.decay, self.wait = controller, S, decay, wait
        self.threads = threads
        self.forward, self.backward = step_functions(controller, S // threads, dt)
        self.built, self._paths = {}, {}

    def split(self, C_hat, e0, xd, us) -> list:
        """The tiles, each ``(C_inner, e0, xd, us, learnt)``: a block of each run's starts of
        the stage tables ``xd (K, 3, R S, n)``, ``us`` (:func:`.sensitivity.stage_tables`)
        and of ``e0``, each copied once, contiguous, and the weights of the regressor's inner
        features (:func:`~.stages.identified_model`)."""
        ident = self.controller.identifier
        C_inner = stages.inner_weights(ident, C_hat)[1]
        learnt = stages.rollout_input_matrix(ident, C_hat, self.S)
        R, T = C_hat.shape[0], self.threads

        def blocks(table, dim):  # the rollouts' dimension (R S) -> T of (R S / T)
            dim %= table.ndim
            parts = table.unflatten(dim, (R, T, self.S // T))
            return [parts.select(dim + 1, k).flatten(dim, dim + 1).contiguous()
                    for k in range(T)]

        return [(C_inner, *tile[:3], tile[3:]) for tile in zip(
            blocks(e0, 0), blocks(xd, -2), blocks(us, -2),
            *([] if learnt is None else [blocks(learnt, 0)]))]

    def _inputs(self, W, tables):
        """One step's inputs of each package (the first step's: what their keys record)."""
        C_inner, e0, xd, us, learnt = tables
        x = xd[0, 0] + e0
        forward = (x, torch.zeros_like(x[:, 0]), W, C_inner, xd[0], us[0], *learnt)
        backward = (x, W, C_inner, xd[0], us[0], torch.zeros_like(x), forward[1], *learnt)
        return forward, backward

    def _package_args(self, args, which):
        graph = self.forward if which == "forward" else self.backward
        return graph, self.forward, args[which == "backward"], args[0], {}, {"adjoint": which}

    def prepare(self, W, *tables) -> None:
        """Start building both packages for these shapes (:func:`torchadp.aot.prepare`)."""
        args = self._inputs(W, self.split(*tables)[0])
        key = self._key(args[0])
        for which in ("forward", "backward"):
            self._paths[key, which] = aot.prepare(*self._package_args(args, which),
                                                  queued=not self.wait)

    @staticmethod
    def _key(args) -> tuple:
        return tuple((tuple(a.shape), a.dtype, a.device.type) for a in args)

    def _runs(self, W, tables):
        """The two packages' ``run``s for these shapes; None where either is not to hand."""
        args = self._inputs(W, tables)
        key = self._key(args[0])
        if key not in self.built:
            runs = []
            for which in ("forward", "backward"):
                package = self._package_args(args, which)
                if (key, which) not in self._paths:  # a fingerprint runs a step: taken once
                    self._paths[key, which] = aot.package_path(*package[1:4], package[4],
                                                               package[5])
                built = aot.packaged(*package, runners=self.threads,
                                     path=self._paths[key, which], wait=self.wait)
                if built is aot.PENDING:  # asked again at the next evaluation
                    return None
                runs.append(None if built is None else built[0])
            self.built[key] = None if None in runs else runs
        return self.built[key]

    def __call__(self, W, tiles):
        """``(J, stable, dJ/dW)``, each per run, of the weights ``W (R, l)`` on :meth:`split`'s
        tiles; None where the packages are not to hand."""
        runs = self._runs(W, tiles[0])
        if runs is None:
            return None
        parts = _threads.in_parallel([functools.partial(evaluate, *runs, W, tile, self.S,
                                                        self.decay) for tile in tiles])
        if len(parts) == 1:
            return parts[0]
        J, stable, grad = (torch.stack(figures) for figures in zip(*parts))
        # (a tile's J is the mean over its starts, its gradient a part of the whole's)
        return J.mean(0), stable.all(0), grad.sum(0)


def evaluate(forward, backward, W, tables, S: int, decay: float):
    """``(J, stable, dJ/dW)`` per run: ``forward`` from the starts, then ``backward`` from the end.

    ``forward``, ``backward``: :func:`step_functions`' (or their packages);
    ``tables``: a tile of :meth:`Adjoint.split`'s; ``S`` starts a run in all the tiles
    (each rollout's weight in its run's ``J`` is ``1 / (S |e0|^2)``). ``J`` is the mean over
    the tile's starts, ``dJ/dW`` the tile's part of the whole's.
    """
    C_inner, e0, xd, us, learnt = tables
    x, cost = xd[0, 0] + e0, e0.new_zeros(e0.shape[0])
    states = [x]
    for i in range(xd.shape[0]):
        x, cost = forward(x, cost, W, C_inner, xd[i], us[i], *learnt)
        states.append(x)
    J, stable, finite = stages.rollout_figures(x, cost, e0, xd[-1, 2], W.shape[0], decay)
    c_bar = 1 / (S * (e0 * e0).sum(-1))  # each rollout's weight in its run's mean
    x_bar, W_bar = torch.zeros_like(x), torch.zeros_like(W)
    for i in reversed(range(xd.shape[0])):
        x_bar, part = backward(states[i], W, C_inner, xd[i], us[i], x_bar, c_bar, *learnt)
        W_bar = W_bar + part
    return (torch.where(finite, J, torch.full_like(J, float("inf"))), stable,
            torch.where(finite[:, None], W_bar, torch.zeros_like(W_bar)))
