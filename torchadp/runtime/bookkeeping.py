"""The loop's bookkeeping: each booked sample recorded, watched for excitation and logged."""

from __future__ import annotations

import warnings

import torch

from ..monitor.guard import ExcitationWarning


class Bookkeeping:
    """The bookkeeping role of :class:`~torchadp.OnlineLoop` (a mixin): between samples or chunks.

    A booked sample goes to the recorder (every ``record_every``), the
    excitation watch (the recorded ones) and the logger (every ``log_every``).
    """

    def _book(self, steps, x, u, C_hat, W_hat, ranges, learning, diagnostics):
        """Record, watch and log the samples ``steps`` (a list, ascending).

        ``x``, ``u``, ``C_hat``, ``W_hat`` hold those samples along a leading
        dimension; ``ranges[name]`` is ``(lambda_min, lambda_max)`` of ``P1`` or
        ``P2`` there (each ``(R, B)``, or None without that law); ``learning``
        the gate's mask ``(R, B)`` or None; ``diagnostics`` those of
        :meth:`OnlineStep.diagnostics <torchadp.OnlineStep.diagnostics>`, ``(R, B)``.
        """
        zero = x.new_zeros(x.shape[:2])
        lam = {name: zero if r is None else r[0] for name, r in ranges.items()}
        rows = self.recorder.rows(steps)
        xd = self.sim.ref[0]
        if rows:
            self.recorder.book(steps, rows, x, xd, u, C_hat, W_hat, lam)
            if self.watch is not None:
                idx = torch.tensor(rows, device=x.device)
                reports = self.monitor.update([steps[r] for r in rows], self.dt, {
                    name: None if r is None else (r[0][idx], r[1][idx])
                    for name, r in ranges.items()}, None if learning is None else learning[idx])
                for name, i, _, text in reports:
                    warnings.warn(text, ExcitationWarning, stacklevel=5)
                    self.logger.log_event(f"events/loss_of_excitation_{name}", text, step=i)
            runs = self.sampled.input_bound_news(C_hat[rows[-1]])
            if runs:
                text = (f"the learnt input matrix B_hat of runs {runs} has reached the boundary "
                        f"of its input_set at t = {steps[rows[-1]] * self.dt:.3f} s: the "
                        f"identifier law holds it there")
                warnings.warn(text, UserWarning, stacklevel=5)
                self.logger.log_event("events/input_gain_at_bound", text, step=steps[rows[-1]])
        if self.log.active:
            self.log.log(steps, x, xd, u, C_hat, W_hat, lam, diagnostics)

    def _book_current(self, i):
        """:meth:`_book` of the current sample ``i`` (the eager loop)."""
        if i % self.record_every and not self.log.due(i):
            return
        ident, critic = self.controller.identifier, self.controller.critic
        ranges = {name: None if law is None or law.eigenvalue_range() is None
                  else tuple(v[None] for v in law.eigenvalue_range())
                  for name, law in (("P1", self.identifier_law), ("P2", self.critic_law))}
        learning = self.sampled.learning
        diagnostics = {} if not self.log.due(i) else {
            k: v[None] for k, v in self.sampled.step_over(1).diagnostics(self._live()).items()}
        self._book([i], self.x[None], self.u[None], ident.C_hat[None], critic.W_hat[None],
                   ranges, None if learning is None else learning[None], diagnostics)
