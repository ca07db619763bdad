r"""The improvement's objective and its gradient by forward sensitivities, as one graph.

:func:`~torchadp.improvement.rollout.closed_loop_cost` takes its gradient in
``W`` by autograd through the rollout: in Python, a few thousand small
operations forward and as many back, for each of BFGS's evaluations (the
paper's run: 0.86 s of its 1.0 s loop; at 1024 runs, minutes). Here the
derivative of the state in the weights, ``Sx = dx/dW (n x l)``, and of the
running cost are carried beside the state through the same RK4 steps:

.. math::
    \dot S_x = (A + \hat C^T \partial f/\partial x)\, S_x + B\, \partial u_e/\partial W,
    \qquad \partial u_e/\partial W_k = -G \big((T_k + T_k^T) e + M_s S_{x,k}\big),

with ``ue = -G M_s e``, ``M_s = M + M^T``, ``M = sum_k W_k T_k`` (a critic of
quadratic forms, :meth:`~torchadp.bases.Basis.quadratic_form`) and
``G = 1/2 R^-1 B^T`` (a constant ``B``). RK4 applied to the state and its
sensitivities together is the derivative of RK4 applied to the state, so the
gradient is the one autograd gives (a test holds them to 1e-10). The result
is a pure function of tensors with one loop (``scan``) and no autograd:
:func:`packaged` builds it into a package (:mod:`torchadp.aot`) and runs it as
C++.
"""

from __future__ import annotations

import functools
import math

import torch

from .. import _threads
from .. import aot
from ..bases import Basis, Concatenated, Custom


def applies(controller) -> bool:
    """Whether :func:`cost_and_gradient` serves this controller.

    A critic of quadratic forms, a constant ``B`` and a regressor whose
    Jacobian is written out (``torch.func``'s cannot go inside the graph's loop:
    a :class:`~torchadp.bases.Custom` regressor needs its ``jacobian``).
    """
    return (controller.critic.basis.quadratic_form() is not None
            and controller.identifier.B is not None
            and _closed_form(controller.identifier.regressor))


def _closed_form(basis) -> bool:
    """Whether ``basis`` computes its Jacobian itself (not by :mod:`torch.func`)."""
    if isinstance(basis, Custom):
        return basis.jacobian_fn is not None
    if isinstance(basis, Concatenated):
        return all(_closed_form(part) for part in basis.parts)
    return type(basis)._jacobian is not Basis._jacobian


def cost_and_gradient(controller, dt: float, decay: float, graph: bool = False,
                      per_rollout: bool = False):
    """``f(W, C_hat, e0, xd, us) -> (J, stable, dJ/dW)`` of the identified model's rollouts.

    The arguments are those of :func:`~torchadp.improvement.rollout.closed_loop_cost`
    after :func:`~torchadp.improvement.rollout.rollout_tables`: ``W (B, l)``,
    ``C_hat (B, p, n)``, ``e0 (B S, n)``, and the stage tables ``xd (K, 3, B S, n)``
    and ``us (K, 3, B S, m)`` (the reference and the steady-state control at the
    start, middle and end of each of the ``K`` steps of length ``dt``).
    Returns ``J (B,)`` and ``stable (B,)`` as ``closed_loop_cost`` does and the
    gradient ``(B, l)`` (zero where ``J`` is not finite). ``graph=True``: the
    steps as a ``scan`` (for export), else a Python loop; the same arithmetic.
    ``per_rollout=True``: each rollout's figures instead (:func:`reduce_starts` makes
    the runs' of them), so that the starts can be split among threads. Inside,
    the rollouts lie along the trailing dimensions (``x`` as ``(n, B, S)``), so
    that a built graph's loops run over them innermost.
    """
    ident, critic = controller.identifier, controller.critic
    A, Bm, G, Q, R = ident.A, ident.B, critic.G, critic.Q, critic.R
    T = critic.basis.quadratic_form().to(A)
    T_sym = T + T.mT                                          # (l, n, n)
    regressor = ident.regressor
    # the rollouts lie along the last dimensions, the small ones lead: a graph's loops run
    # over the rollouts innermost, where SIMD serves; constants as (., ., 1, 1)
    A_, B_, G_, Q_, R_ = (c[..., None, None] for c in (A, Bm, G, Q, R))
    T_ = T_sym.permute(1, 2, 0)[..., None, None]              # (n, n, l, 1, 1): [i, j, k]

    def mv(M, v):  # sum_j M[i, j, ...] v[j, ...]
        return (M * v.unsqueeze(0)).sum(1)

    def run(W, C_hat, e0, xd, us):
        Bn, l = W.shape
        n, m = e0.shape[-1], us.shape[-1]
        S = e0.shape[0] // Bn
        M = torch.einsum("bk,kij->ijb", W, T_sym)[..., None]       # M + M^T: (n, n, B, 1)
        C_T = C_hat.permute(2, 1, 0)[..., None].contiguous()        # C_hat^T: (n, p, B, 1)

        def lead(v, d):  # (..., B S, d) -> (..., d, B, S)
            return v.unflatten(-2, (Bn, S)).movedim(-1, -3)

        def rows(v):  # (..., B, S) -> (B S, ...)
            return v.movedim((-2, -1), (0, 1)).flatten(0, 1)

        def rate(x, Sx, xr, u_s):  # x (n, B, S), Sx (n, l, B, S)
            e = x - xr
            dV = mv(M, e)                                           # (M + M^T) e
            ue = -mv(G_, dV)
            # d((M + M^T) e)/dW_k = (T_k + T_k^T) e + (M + M^T) Sx_k
            dVdW = (T_ * e[None, :, None]).sum(1) + mv(M[:, :, None], Sx)   # (n, l, B, S)
            duedW = -mv(G_[:, :, None], dVdW)                        # (m, l, B, S)
            flat = rows(x)
            f = regressor(flat).unflatten(0, (Bn, S)).permute(2, 0, 1)               # (p, B, S)
            Jf = regressor.jacobian(flat).unflatten(0, (Bn, S)).permute(2, 3, 0, 1)  # (p, n, B, S)
            x_dot = mv(A_, x) + mv(C_T, f) + mv(B_, u_s + ue)
            Jx = A_ + mv(C_T[:, :, None], Jf)                        # d x'/dx = A + C_hat^T df/dx
            S_dot = mv(Jx[:, :, None], Sx) + mv(B_[:, :, None], duedW)
            Qe, Rue = mv(Q_, e), mv(R_, ue)
            running = (Qe * e).sum(0) + (Rue * ue).sum(0)
            d_running = 2 * ((Qe[:, None] * Sx).sum(0) + (Rue[:, None] * duedW).sum(0))
            return x_dot, S_dot, running, d_running

        def step(carry, tables):
            # carried with the runs and starts as one dimension: one layout whatever B (a
            # unit dimension's stride may differ between the loop's input and its output)
            carry = tuple(v.unflatten(-1, (Bn, S)) for v in carry)
            (x, Sx), (xr, u_s) = carry[:2], tables
            k1 = rate(x, Sx, xr[0], u_s[0])
            k2 = rate(x + (0.5 * dt) * k1[0], Sx + (0.5 * dt) * k1[1], xr[1], u_s[1])
            k3 = rate(x + (0.5 * dt) * k2[0], Sx + (0.5 * dt) * k2[1], xr[1], u_s[1])
            k4 = rate(x + dt * k3[0], Sx + dt * k3[1], xr[2], u_s[2])
            return tuple((v + (dt / 6) * (a + 2 * (b + c) + d)).flatten(-2)
                         for v, a, b, c, d in zip(carry, k1, k2, k3, k4))

        xd, us, e0 = lead(xd, n).contiguous(), lead(us, m).contiguous(), lead(e0, n)
        carry = tuple(v.flatten(-2) for v in (xd[0, 0] + e0, e0.new_zeros(n, l, Bn, S),
                                               e0.new_zeros(Bn, S), e0.new_zeros(l, Bn, S)))
        if graph:
            from torch._higher_order_ops.scan import scan

            carry, _ = scan(lambda c, xs: (step(c, xs), xs[0].new_zeros(0)), carry, (xd, us))
        else:
            for i in range(xd.shape[0]):
                carry = step(carry, (xd[i], us[i]))
        x, _, cost, dcost = (v.unflatten(-1, (Bn, S)) for v in carry)
        norm0 = (e0 * e0).sum(0)
        e_end = x - xd[-1, 2]
        rollouts = (rows(cost / norm0), rows(dcost / norm0),
                    rows(torch.isfinite(x).all(0) & torch.isfinite(cost)),
                    rows((e_end * e_end).sum(0) <= decay ** 2 * norm0))
        return rollouts if per_rollout else reduce_starts(*(v.reshape(Bn, S, *v.shape[1:])
                                                      for v in rollouts))

    return run


def reduce_starts(J, grad, finite, decayed):
    """``(J (B,), stable (B,), dJ/dW (B, l))`` of the rollouts' ``(B, S)`` figures.

    ``J``: each rollout's cost over ``|e0|^2``; ``grad (B, S, l)`` its
    gradient; ``finite``: its state and cost finite; ``decayed``: its error
    fell to ``decay`` of its start. A run's ``J`` is the mean over its starts
    (inf where one is not finite, its gradient zero there); stable where
    every start decayed and all are finite.
    """
    finite = finite.all(-1)
    J, grad = J.mean(-1), grad.mean(1)
    return (torch.where(finite, J, torch.full_like(J, math.inf)), decayed.all(-1) & finite,
            torch.where(finite[:, None], grad, torch.zeros_like(grad)))


def stage_tables(table: torch.Tensor) -> torch.Tensor:
    """``(2 K + 1, ...)`` values at every half step -> ``(K, 3, ...)``, each step's stage times."""
    K = (table.shape[0] - 1) // 2
    return torch.stack([table[0:-1:2], table[1::2], table[2::2]], 1)[:K]


class Packaged:
    """:func:`cost_and_gradient` built into a package per input shape (:mod:`torchadp.aot`).

    ``tiles``: the starts are split into that many equal parts (or the most
    at most that which divide them), each run by the package in a thread of
    its own (its C++ releases the GIL): every run's rollouts from each part
    of its starts, joined before the runs' figures are made of them
    (:func:`reduce_starts`), so the numbers do not depend on the split.
    ``None`` is returned by :meth:`__call__` where packages are off or the
    graph could not be built: the caller takes its autograd path then.
    """

    def __init__(self, controller, dt: float, decay: float, tiles: int = 1):
        self.eager = cost_and_gradient(controller, dt, decay, per_rollout=True)
        self.graph = cost_and_gradient(controller, dt, decay, graph=True, per_rollout=True)
        self.tiles, self.built, self._paths = tiles, {}, {}  # paths: those prepare() found

    #: a tile of at least this many rollouts is built with SIMD C++ (its loops run over the
    #: rollouts): 11 against 17 us a rollout on the paper's plant, for 5 to 8 s more to build
    #: (the paper's run, 128 rollouts a tile, keeps the scalar build: a first run's time)
    SIMD_ROLLOUTS = 2048

    def split(self, C_hat, e0, xd, us) -> list:
        """The ``W``-free tables (:func:`cost_and_gradient`'s) of each tile: every run, a part of its starts."""
        Bn = C_hat.shape[0]
        S = e0.shape[0] // Bn
        count = next(t for t in range(min(self.tiles, S), 0, -1) if S % t == 0)
        size = S // count

        def part(table, k):  # (..., B S, d): the starts k size .. (k + 1) size of every run
            lead, d = table.shape[:-2], table.shape[-1]
            rows = table.reshape(*lead, Bn, S, d)[..., k * size:(k + 1) * size, :]
            return rows.reshape(*lead, Bn * size, d).contiguous()  # a package reads it so

        return [(C_hat, *(part(table, k) for table in (e0, xd, us))) for k in range(count)]

    def _package_args(self, args):
        first = (*args[:3], args[3][:1], args[4][:1])  # one step: what the key records
        options = {"cpp.vec_isa_ok": args[2].shape[0] >= self.SIMD_ROLLOUTS}
        return self.graph, self.eager, args, first, options

    @staticmethod
    def _key(args) -> tuple:
        return tuple((tuple(a.shape), a.dtype, a.device.type) for a in args)

    def prepare(self, W, *tables) -> None:
        """Start building the package for the tiles of these shapes (:func:`torchadp.aot.prepare`)."""
        args = (W, *self.split(*tables)[0])
        self._paths[self._key(args)] = aot.prepare(*self._package_args(args))

    def __call__(self, W, tiles: list):
        """``(J, stable, dJ/dW)`` of the runs' weights ``W`` on the tables :meth:`split` made."""
        key = self._key((W, *tiles[0]))
        if key not in self.built:
            built = aot.packaged(*self._package_args((W, *tiles[0])), runners=len(tiles),
                                 path=self._paths.get(key))
            self.built[key] = None if built is None else built[0]
        run = self.built[key]
        if run is None:
            return None
        parts = _threads.in_parallel([functools.partial(run, W, *tile) for tile in tiles])
        Bn = W.shape[0]
        return reduce_starts(*(torch.cat([part[i].reshape(Bn, -1, *part[i].shape[1:])
                                          for part in parts], 1) for i in range(4)))
