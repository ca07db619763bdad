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
import operator

import torch

from ..bases import Basis, Concatenated, Custom
from ..compile import internals
from ..compile import packages as aot
from ..utils import threads as _threads


def applies(controller) -> bool:
    """Whether :func:`cost_and_gradient` serves this controller.

    A critic of quadratic forms, a constant known ``B`` and a regressor whose
    Jacobian is written out (``torch.func``'s cannot go inside the graph's loop:
    a :class:`~torchadp.bases.Custom` regressor needs its ``jacobian``).
    """
    return (controller.critic.basis.quadratic_form() is not None
            and controller.identifier.B is not None and not controller.identifier.learns_input
            and _closed_form(controller.identifier.regressor))


def _closed_form(basis) -> bool:
    """Whether ``basis`` computes its Jacobian itself (not by :mod:`torch.func`)."""
    if isinstance(basis, Custom):
        return basis.jacobian_fn is not None
    if isinstance(basis, Concatenated):
        return all(_closed_form(part) for part in basis.parts)
    return type(basis)._jacobian is not Basis._jacobian


def cost_and_gradient(controller, dt: float, decay: float, graph: bool = False,
                      per_rollout: bool = False, written_out: bool | None = None):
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
    the rollouts lie along the trailing dimensions, so that a built graph's
    loops run over them innermost: each number of a rollout an ``(R,)`` tensor
    (``R = B S``) where the sizes are small (:data:`WRITTEN_OUT_MAX`;
    ``written_out`` says which, None: by the sizes), else tensors such as
    ``x (n, R)``; the same numbers to rounding.
    """
    ident, critic = controller.identifier, controller.critic
    T = critic.basis.quadratic_form().to(ident.A)
    T_sym = T + T.mT                                          # (l, n, n)
    l, n = T_sym.shape[:2]
    constants = (ident.A, ident.B, critic.G, critic.Q, critic.R, T_sym)
    if written_out is None:
        written_out = fits_written_out(controller)
    split, rate = (_written_out if written_out else _as_tensors)(*constants, ident.regressor)

    def run(W, C_hat, e0, xd, us):
        Bn, R = W.shape[0], e0.shape[0]  # R rollouts, run by run
        # each run's M + M^T and C_hat^T repeated for its rollouts: every tensor of a step
        # has the rollouts as its one last dimension. M as a sum, not a product of
        # matrices: a package that calls a matrix product (its C shim) keeps all its
        # temporaries on the heap (a tile of 2 runs: 31 against 5 us a rollout)
        M = (T_sym[..., None] * W.T[:, None, None]).sum(0)                    # (n, n, B)
        M = M.repeat_interleave(R // Bn, -1)                                   # (n, n, R)
        C_T = C_hat.permute(2, 1, 0).repeat_interleave(R // Bn, -1)            # (n, p, R)

        def step(carry, tables):  # the carry (N, R): the state, its sensitivities, the cost
            y, (xr, u_s) = split(carry), tables                        # and its gradient
            k1 = rate(y, xr[0], u_s[0], M, C_T)
            k2 = rate([v + (0.5 * dt) * k for v, k in zip(y, k1)], xr[1], u_s[1], M, C_T)
            k3 = rate([v + (0.5 * dt) * k for v, k in zip(y, k2)], xr[1], u_s[1], M, C_T)
            k4 = rate([v + dt * k for v, k in zip(y, k3)], xr[2], u_s[2], M, C_T)
            return torch.cat([(v + (dt / 6) * (a + 2 * (b + c) + d)).reshape(-1, R)
                              for v, a, b, c, d in zip(y, k1, k2, k3, k4)])

        # (..., R, d) -> (..., d, R)
        xd, us, e0 = xd.mT.contiguous(), us.mT.contiguous(), e0.mT
        carry = torch.cat([xd[0, 0] + e0, e0.new_zeros(n * l + 1 + l, R)])
        if graph:
            carry, _ = internals.scan(lambda c, xs: (step(c, xs), xs[0].new_zeros(0)), carry,
                                      (xd, us))
        else:
            for i in range(xd.shape[0]):
                carry = step(carry, (xd[i], us[i]))
        x, cost, dcost = carry[:n], carry[n + n * l], carry[n + n * l + 1:]
        norm0 = (e0 * e0).sum(0)
        e_end = x - xd[-1, 2]
        rollouts = (cost / norm0, (dcost / norm0).T,
                    torch.isfinite(x).all(0) & torch.isfinite(cost),
                    (e_end * e_end).sum(0) <= decay ** 2 * norm0)
        return rollouts if per_rollout else reduce_starts(*(v.reshape(Bn, R // Bn, *v.shape[1:])
                                                      for v in rollouts))

    run.lead_joins = True  # the regressor's joins built rollouts last (torchadp.aot._lead_joins)
    return run


#: the rollouts are written out number by number (:func:`_written_out`) where the regressor's
#: features, the critic's weights and the inputs are at most this many (as the loop's solves,
#: :data:`torchadp.runtime.step.COMPILE_MAX_FEATURES`); above, as tensors of them (:func:`_as_tensors`)
WRITTEN_OUT_MAX = 16


def fits_written_out(controller) -> bool:
    """Whether ``controller``'s rollouts are small enough to write out (:data:`WRITTEN_OUT_MAX`)."""
    ident = controller.identifier
    return max(ident.regressor.n_features, controller.critic.basis.n_features,
               ident.B.shape[1]) <= WRITTEN_OUT_MAX


def _features(regressor, x: torch.Tensor):
    """``f (p, R)`` and ``df/dx (p, n, R)`` at the rollouts' states ``x (n, R)``.

    The regressor takes ``(R, n)``: here ``x`` transposed, so its reads of a
    coordinate are whole rows of rollouts; its joins too, in a built graph
    (:func:`torchadp.aot._lead_joins`).
    """
    return regressor(x.T).T, regressor.jacobian(x.T).permute(1, 2, 0)


def _written_out(A, Bm, G, Q, R, T_sym, regressor):
    """``(split, rate)`` of the rollouts with each of their numbers an ``(R,)`` tensor.

    Every operation of a step is then elementwise over the rollouts: a built
    graph runs it in a few loops over them, in SIMD, where the tensors' small
    products and sums (:func:`_as_tensors`) are loops of their own (the
    paper's, a tile of 128 rollouts, one thread: 5.0 against 9.8 us a rollout
    in SIMD, 14.0 against 22.5 in scalar C++). Its graph is twice the size
    (1,325 nodes against 576): longer to export and build. The constants are
    numbers in the code; a 0 drops its term, a 1 its product.
    """
    Af, Bf, Gf, Qf, Rf, Tf = (c.tolist() for c in (A, Bm, G, Q, R, T_sym))
    l, n, m = len(Tf), len(Af), len(Rf)

    def lin(coeffs, values):  # sum_j c_j v_j; a constant 0 drops its term, a 1 its product
        terms = [v if isinstance(c, float) and c == 1.0 else c * v
                 for c, v in zip(coeffs, values) if not (isinstance(c, float) and c == 0.0)]
        return functools.reduce(operator.add, terms) if terms else 0.0

    def split(y):  # (N, R) -> N tensors (R,)
        return list(y)

    def rate(y, xr, u_s, M, C_T):
        x = y[:n]
        Sx = [y[n + i * l:n + (i + 1) * l] for i in range(n)]   # Sx[i][k] = dx_i/dW_k
        e = [x[i] - xr[i] for i in range(n)]
        dV = [lin(M[i], e) for i in range(n)]                    # (M + M^T) e
        ue = [-lin(Gf[a], dV) for a in range(m)]
        dVdW = [[lin(Tf[k][i], e) + lin(M[i], [Sx[j][k] for j in range(n)])
                 for k in range(l)] for i in range(n)]
        duedW = [[-lin(Gf[a], [dVdW[i][k] for i in range(n)]) for k in range(l)]
                 for a in range(m)]
        f, Jf = _features(regressor, torch.stack(x))
        u = [u_s[a] + ue[a] for a in range(m)]
        x_dot = [lin(Af[i], x) + lin(C_T[i], f) + lin(Bf[i], u) for i in range(n)]
        Jx = [[Af[i][j] + lin(C_T[i], Jf[:, j]) for j in range(n)] for i in range(n)]
        S_dot = [lin(Jx[i], [Sx[j][k] for j in range(n)])
                 + lin(Bf[i], [duedW[a][k] for a in range(m)])
                 for i in range(n) for k in range(l)]
        Qe, Rue = [lin(Qf[i], e) for i in range(n)], [lin(Rf[a], ue) for a in range(m)]
        running = lin(Qe, e) + lin(Rue, ue)
        d_running = [2 * (lin(Qe, [Sx[i][k] for i in range(n)])
                          + lin(Rue, [duedW[a][k] for a in range(m)])) for k in range(l)]
        return [*x_dot, *S_dot, running, *d_running]

    return split, rate


def _as_tensors(A, Bm, G, Q, R, T_sym, regressor):
    """``(split, rate)`` of the rollouts as tensors ``x (n, R)``, ``Sx (n, l, R)``, ...

    The small dimensions lead, so that a built graph's loops run over the
    rollouts innermost; its size does not grow with ``n`` and ``l``.
    """
    l, n = T_sym.shape[:2]
    A_, B_, G_, Q_, R_ = (c[..., None] for c in (A, Bm, G, Q, R))  # (., ., 1)
    T_ = T_sym.permute(1, 2, 0)[..., None]                    # (n, n, l, 1): [i, j, k]

    def mv(M, v):  # sum_j M[i, j, ...] v[j, ...]
        return (M * v.unsqueeze(0)).sum(1)

    def split(y):  # (N, R) -> x, Sx, the cost, its gradient
        return [y[:n], y[n:n + n * l].unflatten(0, (n, l)), y[n + n * l], y[n + n * l + 1:]]

    def rate(y, xr, u_s, M, C_T):
        x, Sx = y[:2]
        e = x - xr
        dV = mv(M, e)                                               # (M + M^T) e
        ue = -mv(G_, dV)
        # d((M + M^T) e)/dW_k = (T_k + T_k^T) e + (M + M^T) Sx_k
        dVdW = (T_ * e[None, :, None]).sum(1) + mv(M[:, :, None], Sx)   # (n, l, R)
        duedW = -mv(G_[:, :, None], dVdW)                            # (m, l, R)
        f, Jf = _features(regressor, x)
        x_dot = mv(A_, x) + mv(C_T, f) + mv(B_, u_s + ue)
        Jx = A_ + mv(C_T[:, :, None], Jf)                            # d x'/dx = A + C_hat^T df/dx
        S_dot = mv(Jx[:, :, None], Sx) + mv(B_[:, :, None], duedW)
        Qe, Rue = mv(Q_, e), mv(R_, ue)
        running = (Qe * e).sum(0) + (Rue * ue).sum(0)
        d_running = 2 * ((Qe[:, None] * Sx).sum(0) + (Rue[:, None] * duedW).sum(0))
        return [x_dot, S_dot, running, d_running]

    return split, rate


def reduce_starts(J, grad, finite, decayed):
    """``(J (B,), stable (B,), dJ/dW (B, l))`` of the rollouts' ``(B, S)`` figures.

    ``J``: each rollout's cost over ``|e0|^2``; ``grad (B, S, l)`` its
    gradient; ``finite``: its state and cost finite; ``decayed``: its error
    fell to ``decay`` of its start. A run's ``J`` is the mean over its starts
    (inf where one is not finite, its gradient zero there); stable where
    every start decayed and all are finite.
    """
    finite = finite.all(-1)
    # a contiguous grad: torch's sum over a strided one adds in another order, so the runs'
    # figures would depend on how the rollouts were laid out (whole, or joined from tiles)
    J, grad = J.mean(-1), grad.contiguous().mean(1)
    return (torch.where(finite, J, torch.full_like(J, math.inf)), decayed.all(-1) & finite,
            torch.where(finite[:, None], grad, torch.zeros_like(grad)))


def stage_tables(table: torch.Tensor) -> torch.Tensor:
    """``(2 K + 1, ...)`` values at every half step -> ``(K, 3, ...)``, each step's stage times.

    A view (step ``k``'s last stage is step ``k + 1``'s first): the tiles
    (:meth:`Packaged.split`) copy it once, into their own layout.
    """
    K = (table.shape[0] - 1) // 2
    return table.as_strided((K, 3, *table.shape[1:]), (2 * table.stride(0), *table.stride()),
                            table.storage_offset())


#: a tile, one call of a package, holds at most this many rollouts (a block of runs and a
#: block of their starts): its numbers stay in the cache and on the stack.
#: The paper's written out, SIMD, one thread: 5.0 us a rollout at 128, 6.5 at 1024 (its
#: temporaries on the heap), 11.5 at 8192
TILE_ROLLOUTS = 128


class Packaged:
    """:func:`cost_and_gradient` built into a package per input shape (:mod:`torchadp.aot`).

    The rollouts are split into tiles of at most :data:`TILE_ROLLOUTS` (a
    block of runs and a block of their starts, :meth:`split`), run by the
    package in ``threads`` threads at once (its C++ releases the GIL), each
    taking every ``threads``-th tile; they are joined before the runs' figures
    are made of them (:func:`reduce_starts`), so the numbers do not depend on
    the split. ``rollouts``: those of one evaluation; from
    :data:`SIMD_ROLLOUTS` on, the rollouts are written out where the sizes
    allow (:data:`WRITTEN_OUT_MAX`) and built with SIMD. ``None`` is returned
    by :meth:`__call__` where packages are off or the graph could not be
    built, and (``wait=False``) while its package is being built in a
    background process: the caller takes its autograd path then.
    """

    #: an evaluation of at least this many rollouts (8 runs of 256 starts) is written out
    #: and built with SIMD, quick to run and slow to build: the paper's, one thread, 128 a
    #: tile, 5.0 us a rollout against 22.5 us as tensors in scalar C++ (9.8 in SIMD), for
    #: 36 s to export and build against 20 (27). Below, the first run's time decides (the
    #: paper's run: 256 rollouts an evaluation, 14 evaluations)
    SIMD_ROLLOUTS = 2048

    def __init__(self, controller, dt: float, decay: float, threads: int = 1,
                 rollouts: int = 0, wait: bool = True):
        large = rollouts >= self.SIMD_ROLLOUTS
        self.written_out = large and fits_written_out(controller)
        # the key's sample (one step, recorded call by call): as tensors, the same inputs
        # and constants as written out, read in a tenth of the torch calls
        self.sample = cost_and_gradient(controller, dt, decay, per_rollout=True,
                                        written_out=False)
        self.graph = cost_and_gradient(controller, dt, decay, graph=True, per_rollout=True,
                                       written_out=self.written_out)
        self.options = {"cpp.vec_isa_ok": large}
        self.threads, self.wait = threads, wait
        self.built, self._paths = {}, {}  # paths: those prepare() found

    def split(self, C_hat, e0, xd, us) -> list:
        """``(runs, tables)`` of each tile: a block of runs (a slice) and the ``W``-free tables
        (:func:`cost_and_gradient`'s) of a block of their starts, blocks of starts within a
        block of runs. As many starts as fit (they lie innermost in a tile), then runs.
        Each table is copied once, into the tiles' order (a tile is a view of it).
        """
        Bn = C_hat.shape[0]
        S = e0.shape[0] // Bn
        starts = next(d for d in range(min(S, TILE_ROLLOUTS), 0, -1) if S % d == 0)
        runs = next(d for d in range(max(1, TILE_ROLLOUTS // starts), 0, -1) if Bn % d == 0)
        blocks = S // starts  # of starts, in a block of runs

        def tiles(table):  # (..., B S, d) -> (tiles, ..., runs starts, d), tile r blocks + k
            lead, d = table.shape[:-2], table.shape[-1]
            parts = table.reshape(*lead, Bn // runs, runs, blocks, starts, d)
            parts = parts.movedim((len(lead), len(lead) + 2), (0, 1))
            return parts.reshape(Bn // runs * blocks, *lead, runs * starts, d).contiguous()

        e0, xd, us = (tiles(t) for t in (e0, xd, us))
        return [(slice(r, r + runs), (C_hat[r:r + runs], e0[i], xd[i], us[i]))
                for i, r in enumerate(r for r in range(0, Bn, runs) for _ in range(blocks))]

    def _package_args(self, args):
        first = (*args[:3], args[3][:1], args[4][:1])  # one step: what the key records
        return (self.graph, self.sample, args, first, self.options,
                {"written_out": self.written_out})

    @staticmethod
    def _key(args) -> tuple:
        return tuple((tuple(a.shape), a.dtype, a.device.type) for a in args)

    def prepare(self, W, *tables) -> None:
        """Start building the package for the tiles of these shapes (:func:`torchadp.aot.prepare`)."""
        runs, first = self.split(*tables)[0]
        args = (W[runs], *first)
        self._paths[self._key(args)] = aot.prepare(*self._package_args(args),
                                                   queued=not self.wait)

    def __call__(self, W, tiles: list):
        """``(J, stable, dJ/dW)`` of the runs' weights ``W`` on the tiles :meth:`split` made."""
        runs, first = tiles[0]
        key = self._key((W[runs], *first))
        threads = min(self.threads, len(tiles))
        if key not in self.built:
            args = self._package_args((W[runs], *first))
            if key not in self._paths:  # the key is taken once: a fingerprint runs a step
                self._paths[key] = aot.package_path(*args[1:])
            built = aot.packaged(*args, runners=threads, path=self._paths[key], wait=self.wait)
            if built is aot.PENDING:  # asked again at the next evaluation
                return None
            self.built[key] = None if built is None else built[0]
        run = self.built[key]
        if run is None:
            return None

        def share(first):  # the tiles first, first + threads, ... one after another
            return [run(W[runs], *tables) for runs, tables in tiles[first::threads]]

        shares = _threads.in_parallel([functools.partial(share, k) for k in range(threads)])
        parts = [shares[k % threads][k // threads] for k in range(len(tiles))]
        size = runs.stop - runs.start
        blocks = len(tiles) // (W.shape[0] // size)  # blocks of starts in a block of runs

        def joined(i):  # figure i of the rollouts, (B, S, ...): the tiles back in run order
            pieces = torch.stack([part[i] for part in parts])
            rest = pieces.shape[2:]
            pieces = pieces.reshape(-1, blocks, size, pieces.shape[1] // size, *rest)
            return pieces.transpose(1, 2).reshape(W.shape[0], -1, *rest)

        return reduce_starts(*(joined(i) for i in range(4)))
