"""What the loop does on a fault: find it, mask the run or stop with the last good state."""

from __future__ import annotations

import warnings

import torch

from ..monitor.guard import SIGNALS, Divergence, find_faults


class FaultHandling:
    """The fault guard's role in :class:`~torchadp.OnlineLoop` (a mixin), after each sample.

    With :class:`~torchadp.FaultGuard`'s ``on_fault='mask'`` a faulty run is
    frozen at its last good state and reported; with ``'raise'`` (or when no
    run is left) the last good state is put back, checkpointed and
    :class:`~torchadp.Divergence` raised.
    """

    def _guard(self, i, xm, bad):
        """The fault checks after sample ``i``: masked runs kept frozen, faults masked or raised."""
        if not self._all_alive:
            self._put(self._good, rows=~self.alive)  # masked runs stay frozen
        faults = self._faults(i, xm, bad)
        if faults:
            if self.guard.on_fault == "raise" or self._good is None:
                self._stop(i, faults)
            self._mask(i, faults)
            if not self.alive.any():
                self._stop(i, faults)

    def _faults(self, i, xm, bad) -> dict:
        """Fault checks on the sample just taken: ``{run: (signal, description)}``.

        ``bad`` is the step's own flag per run (or None): where no run is bad
        and none is masked, nothing more is computed.
        """
        if bad is not None and self._all_alive and not bool(bad.any()):
            return {}
        ident, critic = self.controller.identifier, self.controller.critic
        parts = dict(zip(SIGNALS, (self.x, xm, self.u, ident.C_hat, critic.W_hat)))
        return find_faults(parts, self._bounds, self.alive, i, i * self.dt)

    def _mask(self, i, faults):
        rows = torch.zeros_like(self.alive)
        rows[list(faults)] = True
        self._put(self._good, rows=rows)
        self.alive = self.alive & ~rows
        self._all_alive = False
        for b, (signal, text) in faults.items():
            self.masked[b] = (i, round(i * self.dt, 9), signal)
            warnings.warn(f"masked: {text}", RuntimeWarning, stacklevel=4)
            self.logger.log_event("events/masked_run", f"masked: {text}", step=i)

    def _stop(self, i, faults):
        """Put back the last good state, checkpoint it, flush the logger, raise."""
        run, (signal, text) = next(iter(faults.items()))
        path = None
        if self._good is not None:
            self._put(self._good)
            self.step = self._good_step
            if self.checkpoint_path is not None:
                path = self.save_checkpoint()
        self.logger.flush()
        where = f"; the last good state (step {self.step}) is in {path}" if path else ""
        recorded = self.rec.trimmed(self._records_taken)
        recorded.steps, recorded.wall_s = self.step, self._wall()
        recorded.extra["masked"] = dict(self.masked)
        raise Divergence(f"run stopped: {text}{where}", i, i * self.dt, run, signal, path,
                         recorded)
