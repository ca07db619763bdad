"""The online loop: plant, identifier, critic and control learning together."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable

import torch

from . import _validation as check
from .loggers import Logger, NullLogger
from .optim import ParameterEstimationError
from .tracking import TrackingController


@dataclass
class Trajectory:
    """Signals recorded every ``record_every`` steps (time first, then batch).

    ``t (K,)``, ``x``, ``xd``, ``e`` ``(K, B, n)`` (true state, not the
    measurement), ``u (K, B, m)``, ``C_hat (K, B, p, n)``, ``W_hat (K, B, l)``,
    ``excitation_identifier``, ``excitation_critic`` ``(K, B)`` (``lambda_min``
    of ``P1``, ``P2``), plus ``steps`` and ``wall_s`` of the run.
    """

    t: torch.Tensor
    x: torch.Tensor
    xd: torch.Tensor
    e: torch.Tensor
    u: torch.Tensor
    C_hat: torch.Tensor
    W_hat: torch.Tensor
    excitation_identifier: torch.Tensor
    excitation_critic: torch.Tensor
    steps: int = 0
    wall_s: float = 0.0
    extra: dict = field(default_factory=dict)


def rk4_step(dynamics, x, u, dt):
    """One classical Runge-Kutta step of ``x' = dynamics(x, u)`` with ``u`` held."""
    k1 = dynamics(x, u)
    k2 = dynamics(torch.add(x, k1, alpha=0.5 * dt), u)
    k3 = dynamics(torch.add(x, k2, alpha=0.5 * dt), u)
    k4 = dynamics(torch.add(x, k3, alpha=dt), u)
    return (torch.add(x, k1, alpha=dt / 6).add_(k2, alpha=dt / 3).add_(k3, alpha=dt / 3)
            .add_(k4, alpha=dt / 6))


def _metrics(b, prefix, x, xd, e, u, C_hat, W_hat, ex1, ex2):
    """Scalars of run ``b`` for the logger (one host transfer per tensor)."""
    out = {}
    C = C_hat[b].tolist()
    for i, row in enumerate(C):
        for j, v in enumerate(row):
            out[f"{prefix}C_hat/{i}_{j}"] = v
    for i, v in enumerate(W_hat[b].tolist()):
        out[f"{prefix}W_hat/{i}"] = v
    for name, sig in (("x", x), ("xd", xd), ("e", e), ("u", u)):
        for i, v in enumerate(sig[b].tolist()):
            out[f"{prefix}signals/{name}{i}"] = v
    out[f"{prefix}excitation/lambda_min_P1"] = float(ex1[b])
    out[f"{prefix}excitation/lambda_min_P2"] = float(ex2[b])
    return out


def _truth_metrics(prefix, truth):
    out = {}
    if "C" in truth:
        for i, row in enumerate(truth["C"].tolist()):
            for j, v in enumerate(row):
                out[f"{prefix}C_true/{i}_{j}"] = v
    if "W" in truth:
        for i, v in enumerate(truth["W"].tolist()):
            out[f"{prefix}W_star/{i}"] = v
    return out


def _charts(prefix, p, n, l, n_x, m, truth):
    charts = {}
    for i in range(p):
        for j in range(n):
            tags = [f"{prefix}C_hat/{i}_{j}"] + ([f"{prefix}C_true/{i}_{j}"] if "C" in truth else [])
            charts[f"{prefix}identifier C[{i},{j}]"] = tags
    for i in range(l):
        tags = [f"{prefix}W_hat/{i}"] + ([f"{prefix}W_star/{i}"] if "W" in truth else [])
        charts[f"{prefix}critic W[{i}]"] = tags
    for i in range(n_x):
        charts[f"{prefix}tracking x{i}"] = [f"{prefix}signals/x{i}", f"{prefix}signals/xd{i}"]
    charts[f"{prefix}excitation"] = [f"{prefix}excitation/lambda_min_P1",
                                     f"{prefix}excitation/lambda_min_P2"]
    return charts


def _reference_on(reference, regressor, ts, B, n, dtype, device):
    """``xd``, ``xd'`` and ``f(xd)`` on the time grid ``ts``, each ``(K, B, .)``.

    Evaluated once for the whole run: the reference is known in advance, and
    one vectorised call costs less than one per step.
    """
    K = ts.shape[0]
    xd, xd_dot = reference(ts.to(dtype=dtype, device=device))
    for name, r in (("reference xd", xd), ("reference xd_dot", xd_dot)):
        if not isinstance(r, torch.Tensor) or r.shape not in ((K, n), (K, B, n)):
            raise ValueError(f"{name} must have shape ({K}, {n}) or ({K}, {B}, {n}) for {K} "
                             f"times, got {tuple(getattr(r, 'shape', ()))}")
    f_xd = regressor(xd.to(dtype).reshape(-1, n)).reshape(*xd.shape[:-1], -1)
    return tuple(r.to(dtype).unsqueeze(1).expand(K, B, r.shape[-1]) if r.ndim == 2
                 else r.to(dtype) for r in (xd, xd_dot, f_xd))


def simulate(plant: Callable, controller: TrackingController,
             identifier_law: ParameterEstimationError | None,
             critic_law: ParameterEstimationError | None,
             x0, T: float, dt: float, reference: Callable, *,
             measurement_noise: Callable | None = None, probing: Callable | None = None,
             critic_gate: float | None = None, logger: Logger | None = None, log_every: int = 100,
             log_runs=(0,), record_every: int = 10, truth: dict | None = None,
             compile: bool = False) -> Trajectory:
    """Run plant, identifier, critic and control together from ``t = 0`` to ``T``.

    The controller is sampled every ``dt``: at each sample the (noisy)
    measurement updates the identifier's filters (4), the identifier law (7)
    updates ``C_hat``, the control (29) is computed with the new ``C_hat`` and
    the critic's current ``W_hat``, the critic law (38) takes the HJB sample
    (33) of that control, and the plant (true dynamics, RK4) moves on with the
    control held. The steady-state feed-forward (18) is evaluated at the
    middle of the hold interval, so the held control matches the continuous
    one to ``O(dt^2)`` (evaluated at the sample it would lag by ``dt/2``). All
    ``B`` runs go together along the batch dimension.

    Parameters
    ----------
    plant : callable
        True dynamics ``(x (B, n), u (B, m)) -> x_dot (B, n)``; unknown to the
        controller.
    controller : TrackingController
    identifier_law, critic_law : ParameterEstimationError or None
        Laws on ``controller.identifier.C_hat`` and ``controller.critic.W_hat``;
        None freezes that estimate.
    x0 : array-like (n,) or (B, n)
        Initial true state.
    T, dt : float
        Horizon and sample step (> 0).
    reference : callable
        ``t (K,) -> (xd, xd_dot)``, each ``(K, n)`` or ``(K, B, n)``; evaluated
        once on the whole time grid.
    measurement_noise : callable, optional
        ``t -> (B, n)`` added to the measured state (see :class:`HeldUniformNoise`).
    probing : callable, optional
        ``t -> (B, m)`` added to the applied control.
    critic_gate : float, optional
        If given, a run's critic weights move only while the identifier's
        online error bound ``||M1||_F / lambda_min(P1)``
        (:meth:`ParameterEstimationError.error_bound`, Remark 3) is below it, so
        the critic does not learn the HJB relation (33) through a model that is
        still far off; while it is closed, the critic's ``P2``, ``Q2`` are held
        at zero, so they start when learning does. None: learn from the start
        (the paper).
    logger : Logger, optional
        Receives the signals of the runs in ``log_runs`` every ``log_every`` steps.
    record_every : int, default 10
        Steps between the samples kept in the returned :class:`Trajectory`.
    truth : dict, optional
        ``{'C': (p, n), 'W': (l,)}`` true values, logged beside the estimates.
    compile : bool, default False
        Run each step through :func:`torch.compile` (one graph per step). The
        first step compiles (tens of seconds on a small CPU, cached on disk
        after); it pays off for long horizons.

    Returns
    -------
    Trajectory
    """
    ident, critic = controller.identifier, controller.critic
    T = check.positive_float("T", T)
    dt = check.positive_float("dt", dt)
    for name, every in (("log_every", log_every), ("record_every", record_every)):
        if isinstance(every, bool) or not isinstance(every, int) or every < 1:
            raise ValueError(f"{name} must be a positive integer, got {every!r}")
    for name, law, param in (("identifier_law", identifier_law, ident.C_hat),
                             ("critic_law", critic_law, critic.W_hat)):
        if law is not None and law.estimate is not param:
            raise ValueError(f"{name} must be a law on the controller's own estimate "
                             f"({'identifier.C_hat' if param is ident.C_hat else 'critic.W_hat'})")
    dtype, device = ident.A.dtype, ident.A.device
    B, n, m = ident.batch_size, ident.n, ident.m
    x = check.batched("x0", x0, B, (n,), dtype=dtype, device=device)
    logger = logger or NullLogger()
    truth = {k: torch.as_tensor(v) for k, v in (truth or {}).items()}
    N = max(1, round(T / dt))
    ts = torch.arange(N + 1, dtype=torch.float64) * dt
    xd_all, xd_dot_all, f_xd_all = _reference_on(reference, ident.regressor, ts, B, n, dtype,
                                                 device)
    feedforward = _reference_on(reference, ident.regressor, ts + 0.5 * dt, B, n, dtype, device)
    log_runs = [b for b in log_runs if b < B]
    prefixes = {b: (f"run{b}/" if B > 1 else "") for b in log_runs}

    K = N // record_every + 1
    p, l = ident.p, critic.l
    rec = Trajectory(
        t=ts[::record_every][:K].to(dtype),
        x=x.new_empty(K, B, n), xd=x.new_empty(K, B, n), e=x.new_empty(K, B, n),
        u=x.new_empty(K, B, m), C_hat=x.new_empty(K, B, p, n), W_hat=x.new_empty(K, B, l),
        excitation_identifier=x.new_empty(K, B), excitation_critic=x.new_empty(K, B))
    zeros_B = x.new_zeros(B)

    def excitation(law):
        return zeros_B if law is None else law.excitation()

    if critic_gate is not None:
        critic_gate = check.positive_float("critic_gate", critic_gate)
        if identifier_law is None:
            raise ValueError("critic_gate needs an identifier_law (it gates on its error bound)")

    def learn_critic(cs):
        if critic_law is None:
            return
        if critic_gate is None:
            critic_law.step(cs.xi, cs.target, dt)
            return
        closed = ~identifier_law.error_bound_below(critic_gate)
        critic_law.step(cs.xi, cs.target, dt, update=~closed)
        # data seen through a wrong model must not stay in P2, Q2
        critic_law.restart(closed)

    def record(i, x, u):
        if i % record_every == 0:
            k = i // record_every
            rec.x[k], rec.xd[k], rec.u[k] = x, xd_all[i], u
            rec.e[k] = x - xd_all[i]
            rec.C_hat[k], rec.W_hat[k] = ident.C_hat, critic.W_hat
            rec.excitation_identifier[k] = excitation(identifier_law)
            rec.excitation_critic[k] = excitation(critic_law)
        if i % log_every == 0 and log_runs:
            ex1, ex2 = excitation(identifier_law), excitation(critic_law)
            metrics = {}
            for b in log_runs:
                metrics.update(_metrics(b, prefixes[b], x, xd_all[i], x - xd_all[i], u,
                                        ident.C_hat, critic.W_hat, ex1, ex2))
                if i == 0:
                    metrics.update(_truth_metrics(prefixes[b], truth))
            logger.log_metrics(metrics, step=i)

    for b in log_runs:
        logger.group(_charts(prefixes[b], p, n, l, n, m, truth))

    def learn(xm, u_prev, ref, feedforward_i, first=False):
        """One sample: filters (4) and law (7), control (29), critic law (38)."""
        if first:
            ident.start(xm)
        else:
            ident.update(xm, u_prev, dt)
        if identifier_law is not None:
            identifier_law.step(*ident.regression(), dt)
        cs = controller(xm, ref[0], ref[1], f_x=ident.f_x, f_xd=ref[2], feedforward=feedforward_i)
        learn_critic(cs)
        return cs

    def advance(x, u, noise, probe, ref, feedforward_i):
        """Plant over one hold interval, then the next sample."""
        x = rk4_step(plant, x, u, dt)
        cs = learn(x if noise is None else x + noise, u, ref, feedforward_i)
        return x, (cs.u if probe is None else cs.u + probe)

    if compile:
        advance = torch.compile(advance, dynamic=False)

    def inputs(i):
        noise = None if measurement_noise is None else measurement_noise(i * dt)
        probe = None if probing is None else probing(i * dt)
        ref = (xd_all[i], xd_dot_all[i], f_xd_all[i])
        return noise, probe, ref, tuple(r[i] for r in feedforward)

    start = time.perf_counter()
    with torch.no_grad():
        noise, probe, ref, ff = inputs(0)
        cs = learn(x if noise is None else x + noise, None, ref, ff, first=True)
        u = cs.u if probe is None else cs.u + probe
        record(0, x, u)
        for i in range(1, N + 1):
            x, u = advance(x, u, *inputs(i))
            record(i, x, u)
    rec.steps, rec.wall_s = N, time.perf_counter() - start
    return rec
