"""Policy improvement through the identified model: the cost of a critic's policy by rollout."""

from __future__ import annotations

import math

import torch

from .. import compile as compiling
from ..compile import packages as aot
from ..compile import small
from ..utils import threads as _threads
from ..utils import validation as check
from . import adjoint, sensitivity
from .base import PolicyImprovement
from .stages import (identified_model, rollout_figures, rollout_input_matrix, rollout_rate,
                     rollout_step, value_gradient)

#: rollouts in one evaluation of the improvement's objective at most (runs beyond go in
#: groups): each holds about 40 kB of autograd graph (1024 runs of 256 starts in one: 11 GB)
ROLLOUTS = 16384

#: the fractional parts of k GOLDEN, k = 0, 1, ..., are the most evenly spread sequence in [0, 1)
GOLDEN = (math.sqrt(5) - 1) / 2


def start_directions(n: int, count: int, dtype=torch.float64, device=None) -> torch.Tensor:
    """``count`` unit vectors of ``R^n`` spread over every direction, ``(count, n)``.

    ``n = 2``: equally spaced angles. Otherwise the ``2 n`` signed axes first,
    then (where ``count > 2 n``) seeded Gaussian directions; fewer than
    ``2 n`` takes the first ``count`` of ``e_1, -e_1, e_2, -e_2, ...``.
    """
    if n == 2:
        angles = torch.arange(count, dtype=dtype, device=device) * (2 * math.pi / count)
        return torch.stack([torch.cos(angles), torch.sin(angles)], -1)
    eye = torch.eye(n, dtype=dtype, device=device)
    axes = torch.stack([eye, -eye], 1).reshape(2 * n, n)
    if count <= 2 * n:
        return axes[:count]
    g = torch.Generator().manual_seed(0)
    more = torch.randn(count - 2 * n, n, generator=g, dtype=torch.float64).to(dtype=dtype,
                                                                            device=device)
    return torch.cat([axes, more / more.norm(dim=-1, keepdim=True)])


def rollout_tables(controller, C_hat, e0, t0, reference, horizon: float, dt: float,
                   runs=None):
    """What the rollouts of :func:`closed_loop_cost` read, independent of ``W``.

    Returns ``(e0 (B S, n), xd (2 K + 1, B S, n), us (2 K + 1, B S, m), K, dt)``:
    the starting errors, run-major; the reference and the steady-state
    control (18) at every RK4 stage time (every half step); the number of
    steps and their length (``horizon / K``).
    """
    ident = controller.identifier
    Bn, n = C_hat.shape[0], ident.n
    S = t0.shape[-1]
    e0 = e0.expand(Bn, S, n).reshape(Bn * S, n)
    if t0.ndim == 2:  # one start time per run and start: (1, B S), run-major as the states
        t0 = t0.expand(Bn, S).reshape(1, Bn * S)
    steps = max(1, round(horizon / dt))
    dt = horizon / steps
    # the reference at every RK4 stage time, one call: (2 steps + 1, B S, .)
    times = (t0.reshape(-1)[None, :] + torch.arange(2 * steps + 1, dtype=t0.dtype,
                                                    device=t0.device)[:, None]
             * (0.5 * dt)).reshape(-1)
    K = 2 * steps + 1
    refs = reference(times)
    with torch.no_grad():  # the feed-forward (18) does not depend on W
        if t0.ndim == 1 and all(r.ndim == 2 for r in refs):
            # one reference for every run: what it alone sets (the regressor at xd, xd' - A xd)
            # once per start, not once per run and start
            xd, xd_dot = (r.reshape(K, 1, S, n) for r in refs)
            f_xd = ident.regressor(refs[0]).reshape(K, 1, S, -1)
        else:
            grid = []
            for r in refs:
                if t0.ndim == 2:
                    if r.ndim != 2:
                        raise ValueError("start times per run need a reference shared by the "
                                         "runs (tables (K, n))")
                    grid.append(r.reshape(K, Bn * S, n))
                else:
                    grid.append(_per_run(r if r.ndim == 2 or runs is None else r[:, runs],
                                         K, S, Bn, n))
            xd, xd_dot = (r.reshape(K, Bn, S, n) for r in grid)
            f_xd = ident.regressor(xd.reshape(-1, n)).reshape(K, Bn, S, -1)
        us = _feedforward(controller, xd_dot - small.linear(xd, ident.A), f_xd, xd, C_hat)
        # (copies where the runs share xd: contiguous() copies an expanded tensor 8x faster
        # than reshape does)
        xd = xd.expand(K, Bn, S, n).contiguous().view(K, Bn * S, n)
    return e0, xd, us.reshape(K, Bn * S, -1), steps, dt


def _feedforward(controller, known, f_xd, xd, C_hat):
    """The steady-state control (18) ``us = B^+ (known - C_hat^T f(xd))``, ``(K, B, S, m)``.

    ``known = xd' - A xd``, ``f_xd``, ``xd`` are ``(K, B, S, .)`` or, shared by
    the runs, ``(K, 1, S, .)``; ``C_hat (B, p, n)``. With a constant ``B``,
    ``B^+`` goes into each run's ``C_hat`` first (``(p, m)``, not ``(K, S, n)``
    a run), and ``C_hat^T f`` is one product over all the runs: its tables
    are then those of ``m`` inputs, not ``n`` states, each made once (at 64 runs
    of 256 starts, 26 MB tables; fresh memory costs its page faults here).
    """
    K, Bf, S, p = f_xd.shape
    Bn, n = C_hat.shape[0], C_hat.shape[2]
    if controller.B_pinv is None:  # g(xd)^+ (or a learnt B_hat^+), per run and start
        v = known - torch.einsum("kbsp,bpn->kbsn", f_xd.expand(K, Bn, S, p), C_hat)
        ident = controller.identifier
        if ident.learns_input:  # each run's own B_hat, for all its times and starts
            g = ident.input_matrix(None, C_hat)
            g = g[None, :, None].expand(K, Bn, S, *g.shape[1:]).reshape(-1, *g.shape[1:])
            return small.solve_normal(g, v.reshape(-1, n)).reshape(K, Bn, S, -1)
        return controller.input_inverse(v.reshape(-1, n), xd.expand(K, Bn, S, n).reshape(-1, n)
                                        ).reshape(K, Bn, S, -1)
    # B^+ v of rows v, whatever the state (x unused for a constant B)
    CB = controller.input_inverse(C_hat, None)                         # (B, p, m)
    m = CB.shape[-1]
    if Bf == 1:  # f(xd) shared: (K S, p) @ (p, B m), then the runs before the starts
        unknown = (f_xd.reshape(K * S, p) @ CB.permute(1, 0, 2).reshape(p, Bn * m)).view(
            K, S, Bn, m).transpose(1, 2)
    else:
        unknown = torch.einsum("kbsp,bpm->kbsm", f_xd, CB)
    return (controller.input_inverse(known, xd) - unknown).contiguous()


def closed_loop_cost(dynamics, controller, W, C_hat, e0, t0, reference, horizon: float,
                     dt: float, decay: float = 0.1, runs=None):
    r"""The cost of the critic's policy from given starts, by a differentiable RK4 rollout.

    From each start ``(e0_s, t0_s)`` the plant ``x' = dynamics(x, u)`` starts
    at ``x = xd(t0_s) + e0_s`` under the control (29) of weights ``W`` and
    model ``C_hat``, ``u = us + ue`` with the steady-state control (18)
    ``us = B^+ (xd' - A xd - C_hat^T f(xd))`` and the feedback (28)
    ``ue = -1/2 R^-1 B^T grad Phi(e)^T W`` (both continuous, not sampled), and

    .. math::
        J = \frac{1}{S} \sum_s \frac{1}{|e_{0,s}|^2}
            \int_0^H (e^T Q e + u_e^T R u_e)\, dt

    integrated with the state by RK4 of step ``dt``. Differentiable in ``W``
    (autograd through the rollout). With ``dynamics`` the identified model
    ``A x + B u + C_hat^T f(x)`` this is the improvement's :math:`\hat J`; with
    the true plant and ``C_hat = C`` the truth it is judged by.

    Parameters
    ----------
    dynamics : callable
        ``(x (K, n), u (K, m)) -> x' (K, n)`` over the ``K = B S`` rollouts
        (run-major: rollout ``b S + s`` is start ``s`` of run ``b``).
    controller : TrackingController
        Gives the known ``A``, ``B`` (or ``g(x)``), ``f``, ``Q``, ``R`` and ``Phi``.
    W : Tensor (B, l)
    C_hat : Tensor (B, p, n)
    e0 : Tensor (S, n) or (B, S, n)
        Starting errors, each nonzero.
    t0 : Tensor (S,) or (B, S)
        Start times (the reference's phases); per run only for a reference
        shared by the runs (``(K, n)`` tables).
    reference : callable
        ``t (K,) -> (xd, xd')``, each ``(K, n)`` or ``(K, B, n)``.
    horizon, dt : float
        Length of each rollout and the RK4 step.
    decay : float, default 0.1
        A rollout is stable when ``|e(H)| <= decay |e(0)|``.
    runs : Tensor (B,) of int, optional
        Which runs of a per-run reference ``(K, B_ref, n)`` these are (default:
        all, ``B_ref = B``).

    Returns
    -------
    J : Tensor (B,)
        Infinite for a run with a non-finite rollout.
    stable : Tensor (B,) of bool
        Whether every rollout of the run decayed (``J`` of an unstable one
        stays finite, so that a descent can leave it; a truth that must be
        admissible takes ``inf`` there).
    """
    Bn, S = W.shape[0], t0.shape[-1]
    e0, xd, us, steps, dt = rollout_tables(controller, C_hat, e0, t0, reference, horizon, dt,
                                           runs)
    rate = rollout_rate(controller, dynamics, value_gradient(controller.critic.basis, W, S),
                        rollout_input_matrix(controller.identifier, C_hat, S))
    x, cost = xd[0] + e0, e0.new_zeros(Bn * S)
    for i in range(steps):
        x, cost = rollout_step(rate, x, cost, dt, xd[2 * i:2 * i + 3], us[2 * i:2 * i + 3])
    J, stable, finite = rollout_figures(x, cost, e0, xd[-1], Bn, decay)
    return torch.where(finite, J, torch.full_like(J, math.inf)), stable


def _per_run(r, K, S, Bn, n):
    """A reference table of ``K S`` times as ``(K, B S, n)``, run-major."""
    if r.ndim == 2:
        return r.reshape(K, 1, S, n).expand(K, Bn, S, n).reshape(K, Bn * S, n)
    return r.reshape(K, S, Bn, n).transpose(1, 2).reshape(K, Bn * S, n)


def bfgs(fun, x0: torch.Tensor, iterations: int, tol: float = 1e-8, step: float = 0.1,
         H0: torch.Tensor | None = None, group: int | None = None):
    """Minimise ``fun`` in every run at once: BFGS with a backtracking line search.

    ``fun(x (R, l), rows (R,)) -> (R,)`` is the objective of the runs
    ``rows`` (indices into ``x0``'s batch) at ``x``, differentiated by
    autograd; or ``-> (f (R,), gradient (R, l))``, its gradient given. Each
    run keeps its own inverse-Hessian estimate and step; one iteration is one
    evaluation of ``fun`` and its gradient at the trial points of the runs not
    yet converged (a converged run costs nothing more). A trial is taken where it is finite and lowers ``fun`` by
    Armijo's rule, else the run's step shrinks by 4. The first step of a run
    moves ``step (1 + |x|)`` along the gradient, unless ``H0 (B, l, l)`` gives
    its inverse-Hessian estimate (where finite): a warm start from an earlier
    search. A run stops once its gradient is below ``tol (1 + |fun|)``.
    ``group``: at most this many runs in one evaluation (each evaluation's
    autograd graph is freed before the next; the runs are independent).

    Returns ``(x, f, f0, converged, H)``, each per run; ``f`` is ``fun(x)``,
    ``f0`` is ``fun(x0)``, ``H`` the inverse-Hessian estimates at the end.
    """
    def value_and_grad(x, rows):
        if group is not None and len(rows) > group:
            parts = [value_and_grad(x[i:i + group], rows[i:i + group])
                     for i in range(0, len(rows), group)]
            return tuple(torch.cat(p) for p in zip(*parts))
        x = x.detach().requires_grad_(True)
        with torch.enable_grad():
            f = fun(x, rows)
            if isinstance(f, tuple):  # the gradient given
                return f[0].detach(), f[1].detach()
            finite = torch.isfinite(f)
            (g,) = torch.autograd.grad(torch.where(finite, f, torch.zeros_like(f)).sum(), x)
        return f.detach(), g

    x = x0.detach().clone()
    Bn, l = x.shape
    f, g = value_and_grad(x, torch.arange(Bn, device=x.device))
    f0 = f
    H = torch.eye(l, dtype=x.dtype, device=x.device).expand(Bn, l, l).clone()
    scale = step * (1 + x.norm(dim=-1)) / g.norm(dim=-1).clamp(min=1e-300)
    H = H * scale[:, None, None]
    first = torch.ones(Bn, dtype=torch.bool, device=x.device)
    if H0 is not None:
        warm = torch.isfinite(H0).flatten(1).all(-1)
        H = torch.where(warm[:, None, None], H0.nan_to_num(), H)
        first = ~warm
    alpha = torch.ones(Bn, dtype=x.dtype, device=x.device)
    def done(f, g):
        return torch.isfinite(f) & (g.norm(dim=-1) <= tol * (1 + f.abs()))

    converged = done(f, g)
    for _ in range(iterations):
        active = (~converged & torch.isfinite(f)).nonzero().flatten()
        if not len(active):
            break
        d = -(H @ g.unsqueeze(-1)).squeeze(-1)
        trial = x + alpha[:, None] * d
        f_new, g_new = f.clone(), g.clone()
        f_new[active], g_new[active] = value_and_grad(trial[active], active)
        slope = (g * d).sum(-1)
        ok = (torch.isfinite(f_new) & (f_new <= f + 1e-4 * alpha * slope) & ~converged
              & torch.isfinite(g_new).all(-1))
        s, y = trial - x, g_new - g
        sy = (s * y).sum(-1)
        update = ok & (sy > 1e-12 * s.norm(dim=-1) * y.norm(dim=-1))
        # the first accepted step rescales H to the curvature seen (Nocedal & Wright, 6.20)
        rescale = update & first
        H = torch.where(rescale[:, None, None],
                        torch.eye(l, dtype=x.dtype, device=x.device)
                        * (sy / (y * y).sum(-1).clamp(min=1e-300))[:, None, None], H)
        rho = torch.where(update, 1 / sy.where(update, torch.ones_like(sy)), torch.zeros_like(sy))
        eye = torch.eye(l, dtype=x.dtype, device=x.device)
        V = eye - rho[:, None, None] * s[:, :, None] * y[:, None, :]
        H_new = V @ H @ V.mT + rho[:, None, None] * s[:, :, None] * s[:, None, :]
        H = torch.where(update[:, None, None], H_new, H)
        first = first & ~update
        x = torch.where(ok[:, None], trial, x)
        f = torch.where(ok, f_new, f)
        g = torch.where(ok[:, None], g_new, g)
        alpha = torch.where(ok, torch.ones_like(alpha), torch.where(converged, alpha, alpha / 4))
        converged = converged | done(f, g) | (torch.isfinite(f) & (alpha < 1e-10))
    return x, f, f0, converged, H


class ModelPolicyImprovement(PolicyImprovement):
    r"""Improve the critic's policy on the identified model: gradient descent on its cost.

    Minimises :math:`\hat J(W)`, the closed loop's cost on the *identified*
    plant ``x' = A x + B u + C_hat^T f(x)`` (``g(x)`` for ``B`` where the
    plant has one), by :func:`closed_loop_cost` (RK4, autograd through it;
    with packages on, the same cost and gradient packaged: for a quadratic
    critic and a constant ``B`` by forward sensitivities in one graph,
    :mod:`~torchadp.improvement.sensitivity`, else by a packaged RK4 step
    and its adjoint, :mod:`~torchadp.improvement.adjoint`) and a batched BFGS
    (:func:`bfgs`), warm-started from the current ``W_hat``;
    :class:`PolicyImprovement` decides when, and takes a result only where
    :math:`\hat J` is finite and lower.

    **Which starts define "best".** :math:`\hat J` averages
    ``int_0^H (e^T Q e + ue^T R ue) dt / |e0|^2`` over ``count`` starts
    (:meth:`starts`): errors in ``directions`` unit directions
    (:func:`start_directions`) at the ``radii`` (times the largest tracking
    error the run has seen, the ``scale`` the loop passes), each at its own
    start time in the coming ``window`` seconds of the reference (a
    golden-ratio sequence, so the starts cover the reference's phases). The
    policy it finds is the best in the critic's basis for *that*
    distribution at the time of the improvement; the same cost on the true
    plant is the truth to judge it by (``models.na2014.policy_cost`` is another
    distribution: 64 starts, 4 phases).

    Parameters
    ----------
    horizon : float, default 5.0
        Length of each rollout, s: a few of the closed loop's slowest time
        constants (the cost of the remaining error is left out, and a rollout
        whose error has not fallen to ``decay`` of its start is unstable).
    dt : float, default 0.1
        RK4 step of the rollout, s: below the closed loop's fastest time
        constant. On the paper's plant 0.1 finds a policy whose cost is within
        1e-5 (relative) of the best found with 0.01.
    directions : int, optional
        Start directions; default ``max(8, 2 n)``.
    radii : sequence of float, default (0.1, 0.5)
        Start radii as fractions of the error scale.
    floor : float, default 1e-2
        The smallest error scale (a regulator started at its set point has seen
        no error; the cost, normalised by ``|e0|^2``, is then that of small errors).
    count : int, default 256
        Number of starts. More starts cost no more operations, only larger
        ones; on the paper's plant 64 starts gave best policies that moved
        with the time of the improvement (``W2`` 0.24 to 0.58), 256 did not
        (0.44 to 0.47).
    window : float, optional
        The start times lie in ``[t, t + window)``; default ``8 horizon``.
    iterations : int, default 8
        BFGS iterations per improvement (each one rollout and its gradient),
        warm-started from the run's inverse-Hessian estimate of its last one.
    tol : float, default 1e-5
        A run's improvement has converged once ``|grad J_hat| <= tol (1 + J_hat)``.
        Where the cost is flat in a direction (``W2`` on the paper's plant) a
        looser one stops early along it: at 1e-4 the policies' regret against
        ``policy_cost`` was 0.020 by median over 32 noisy runs, at 1e-5 0.017, at
        1e-6 0.013, for 4.6, 5.1 and 5.9 s of improving.
    decay : float, default 0.1
        See :func:`closed_loop_cost`.
    threads : 'auto' or int, default 'auto'
        Threads the packaged rollouts of an evaluation run in: its tiles of
        at most 128 rollouts (blocks of runs and of their starts), shared
        among them (:class:`.sensitivity.Packaged`; the numbers do not depend
        on it). ``'auto'``: one per core the process may use, at most one per
        tile (the paper's run: 256 rollouts, so two on two cores). The
        adjoint's (:class:`.adjoint.Adjoint`) split each run's starts into
        blocks of at least 128, one a thread (the numbers agree to rounding).
    compile : True, False or 'auto', default 'auto'
        The packaged cost and gradient (:mod:`.sensitivity` where they apply,
        else :mod:`.adjoint`; packages on): ``True`` builds the package at the first
        improvement and waits for it; ``'auto'`` takes it once it is stored,
        building it in a background process meanwhile
        (:func:`torchadp.aot.build_later`) and differentiating by autograd
        until then (the two agree to rounding); ``False``: autograd always.
    every, gate, model_change :
        When to improve: see :class:`PolicyImprovement`.
    """

    def __init__(self, horizon: float = 5.0, dt: float = 0.1, directions: int | None = None,
                 radii=(0.1, 0.5), floor: float = 1e-2, count: int = 256,
                 window: float | None = None,
                 iterations: int = 8, tol: float = 1e-5, decay: float = 0.1,
                 threads="auto", compile="auto", **when):
        super().__init__(**when)
        if compile not in (True, False, "auto"):
            raise ValueError(f"compile must be True, False or 'auto', got {compile!r}")
        self.compile = compile
        self.horizon = check.positive_float("horizon", horizon)
        self.dt = check.positive_float("dt", dt)
        if self.dt > self.horizon:
            raise ValueError(f"dt must not exceed the horizon ({self.horizon}), got {self.dt}")
        self.directions = None if directions is None else check.positive_int(
            "directions", directions)
        self.radii = tuple(check.positive_float("radii", r) for r in radii)
        if not self.radii:
            raise ValueError("radii must hold at least one radius, got none")
        self.floor = check.positive_float("floor", floor)
        self.count = check.positive_int("count", count)
        self.window = (8 * self.horizon if window is None
                       else check.positive_float("window", window))
        self.iterations = check.positive_int("iterations", iterations)
        self.tol = check.positive_float("tol", tol)
        self.decay = check.positive_float("decay", decay)
        if threads != "auto" and (isinstance(threads, bool) or not isinstance(threads, int)
                                  or threads < 1):
            raise ValueError(f"threads must be 'auto' or a positive integer, got {threads!r}")
        self.threads = threads
        self.H = None  # (B, l, l): each run's inverse-Hessian estimate (nan: none yet)
        self._fast = None  # (controller, its packaged objective): see _packaged

    def starts(self, n: int, t: float, scale: torch.Tensor):
        """``(e0 (B, S, n), t0 (S,))``: the start distribution at time ``t``.

        ``scale (B,)`` is the error scale of each run (at least ``floor``). Start ``k`` takes
        direction ``k mod D`` of :func:`start_directions`, radius
        ``(k // D) mod R`` of ``radii``, and its own time ``t + window frac(k
        GOLDEN)``: every start sees another phase of the reference.
        """
        like = dict(dtype=scale.dtype, device=scale.device)
        D = self.directions or max(8, 2 * n)
        k = torch.arange(self.count, dtype=torch.float64)
        unit = start_directions(n, D, **like)[torch.arange(self.count) % D]
        radii = torch.tensor(self.radii, **like)[(torch.arange(self.count) // D) % len(self.radii)]
        t0 = (t + self.window * torch.frac(k * GOLDEN)).to(**like)
        return scale.clamp(min=self.floor)[:, None, None] * (radii[:, None] * unit)[None], t0

    def objective(self, controller, W, t, reference, scale, runs):
        ident = controller.identifier
        C_hat = ident.C_hat.detach()[runs]
        model = identified_model(ident, C_hat, self.count,
                                 rollout_input_matrix(ident, C_hat, self.count))
        e0, t0 = self.starts(ident.n, t, scale)
        return closed_loop_cost(model, controller, W, C_hat, e0, t0, reference, self.horizon,
                                self.dt, self.decay, runs)[0]

    def _packaged(self, controller):
        """The objective with its gradient as packages, or None (autograd then).

        The forward sensitivities in one graph (:mod:`.sensitivity`) where they
        serve the controller, else a packaged RK4 step and its adjoint
        (:mod:`.adjoint`). None where packages are off
        (:func:`torchadp.aot.cache_dir`) or ``compile=False``.
        """
        if not self.compile or not compiling.supported() or aot.cache_dir() is None:
            return None
        if self._fast is None or self._fast[0] is not controller:
            steps = max(1, round(self.horizon / self.dt))
            wait = self.compile is True
            if sensitivity.applies(controller):
                rollouts = min(ROLLOUTS // self.count, controller.critic.batch_size) * self.count
                # at most one thread per tile
                threads = _threads.tiles(self.threads, rollouts, least=sensitivity.TILE_ROLLOUTS)
                fast = sensitivity.Packaged(controller, self.horizon / steps, self.decay,
                                            threads, rollouts, wait=wait)
            else:  # each run's starts in blocks, one a thread, at least TILE_ROLLOUTS each
                threads = _threads.tiles(self.threads, self.count,
                                         least=sensitivity.TILE_ROLLOUTS)
                fast = adjoint.Adjoint(controller, self.count, self.horizon / steps, self.decay,
                                       threads, wait=wait)
            self._fast = controller, fast
        return self._fast[1]

    def prepare(self, controller, reference) -> None:
        """Start building the package of the objective for the batch's first group of runs.

        Its shapes are those of the first :meth:`propose` when every run (up to
        a group) is ready at once: the common case, and the only one at one run.
        A first process then builds it beside the loop's chunk (two cores), not after.
        """
        packaged = self._packaged(controller)
        if packaged is None:
            return
        W = controller.critic.W_hat.detach()
        runs = torch.arange(min(max(1, ROLLOUTS // self.count), W.shape[0]), device=W.device)
        scale = W.new_zeros(len(runs))  # the floor: the tables' values do not matter, shapes do
        packaged.prepare(W[runs], *self._stage_tables(controller, 0.0, reference, scale, runs))

    def _stage_tables(self, controller, t, reference, scale, runs) -> tuple:
        """``(C_hat, e0, xd, us)`` of ``runs`` as :mod:`.sensitivity` takes them (free of ``W``)."""
        ident = controller.identifier
        C_hat = ident.C_hat.detach()[runs]
        e0, t0 = self.starts(ident.n, t, scale)
        e0, xd, us, _, _ = rollout_tables(controller, C_hat, e0, t0, reference, self.horizon,
                                          self.dt, runs)
        return C_hat, e0, sensitivity.stage_tables(xd), sensitivity.stage_tables(us)

    def propose(self, controller, W, t, reference, scale, runs):
        """BFGS from ``W``, with each run's inverse-Hessian estimate of its last improvement.

        A run improved for the first time starts from the mean estimate of the
        batch's runs improved before (the runs of a batch share their plant
        and basis); the first ones from a scaled identity.
        """
        l = W.shape[1]
        if self.H is None or self.H.shape[1:] != (l, l):
            self.H = torch.full((controller.critic.batch_size, l, l), math.nan, dtype=W.dtype,
                                device=W.device)
        H0 = self.H[runs]
        known = torch.isfinite(self.H).flatten(1).all(-1)
        if bool(known.any()):
            cold = ~torch.isfinite(H0).flatten(1).all(-1)
            H0[cold] = self.H[known].mean(0)
        group = max(1, ROLLOUTS // self.count)
        packaged, width = self._packaged(controller), min(group, len(runs))

        def search(part):
            # one group of runs searched to its end (the runs are independent): the W-free
            # tables of each set of its runs evaluated kept for all its iterations (they are a
            # third of an evaluation's cost), one group's tables held at a time
            memo = {}

            def fun(w, rows):
                if packaged is not None:
                    # padded to one width (copies of the last run): one shape, one package
                    count = len(rows)
                    pad = torch.arange(width, device=rows.device).clamp(max=count - 1)
                    key = tuple(rows.tolist())
                    if key not in memo:
                        memo[key] = packaged.split(*self._stage_tables(
                            controller, t, reference, scale[part][rows][pad],
                            runs[part][rows][pad]))
                    out = packaged(w.detach()[pad], memo[key])
                    if out is not None:
                        return out[0][:count], out[2][:count]
                return self.objective(controller, w, t, reference, scale[part][rows],
                                      runs[part][rows])

            return bfgs(fun, W[part], self.iterations, self.tol, H0=H0[part])

        found = [search(slice(i, i + group)) for i in range(0, len(runs), group)]
        W, J, J0, converged, H = (torch.cat(parts) for parts in zip(*found))
        self.H[runs] = H
        return W, J, J0, converged

    def reset(self) -> None:
        super().reset()
        self.H = None

    def state_dict(self) -> dict:
        return {**super().state_dict(), "H": self.H}

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        self.H = state["H"]
