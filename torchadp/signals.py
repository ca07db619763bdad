"""Measurement noise and probing signals, drawn once and replayed by time."""

from __future__ import annotations

import math

import torch

from . import _validation as check


class HeldUniformNoise:
    """Uniform noise in ``[-amplitude, amplitude]``, each draw held for ``hold`` seconds.

    Used for the paper's measurement noise (amplitude 0.1 on ``x1``, ``x2``,
    removed after 4 s) and for probing signals added to ``u``. The whole
    sequence is drawn at construction from a generator seeded with ``seed``,
    one independent sequence per batch entry, and looked up by time, so the
    realisation does not depend on the integration step.

    Parameters
    ----------
    amplitude : float or array-like (size,)
        Maximal amplitude (>= 0), one per channel or shared.
    hold : float
        How long each draw is held (> 0), e.g. 1e-3 s.
    until : float
        The noise is zero from this time on (> 0).
    shape : tuple (B, size)
        Batch size and number of channels.
    seed : int
    dtype, device : optional
    """

    def __init__(self, amplitude, hold: float, until: float, shape: tuple, seed: int = 0,
                 dtype=None, device=None):
        self.hold = check.positive_float("hold", hold)
        self.until = check.positive_float("until", until)
        if len(shape) != 2 or any(isinstance(s, bool) or not isinstance(s, int) or s < 1
                                  for s in shape):
            raise ValueError(f"shape must be (B, size) of positive integers, got {shape!r}")
        amp = torch.as_tensor(amplitude, dtype=dtype or torch.get_default_dtype())
        if amp.ndim > 1 or (amp.ndim == 1 and amp.shape[0] != shape[1]) or not torch.isfinite(
                amp).all() or (amp < 0).any():
            raise ValueError(f"amplitude must be finite and >= 0, a scalar or one per channel "
                             f"({shape[1]}), got {amplitude!r}")
        n_draws = math.ceil(self.until / self.hold - 1e-9)
        g = torch.Generator().manual_seed(int(seed))
        draws = torch.rand(n_draws, *shape, generator=g, dtype=amp.dtype)
        self.table = ((2 * draws - 1) * amp).to(device)
        self.zero = torch.zeros(shape, dtype=amp.dtype, device=device)

    def on_grid(self, t: torch.Tensor) -> torch.Tensor:
        """The noise at each time of ``t (K,)``, shape ``(K, B, size)`` (as :meth:`__call__`)."""
        t = t.to(torch.float64).cpu()
        i = torch.floor(t / self.hold + 1e-9).long()
        off = (t >= self.until - 1e-12) | (i < 0)
        rows = self.table[i.clamp(0, self.table.shape[0] - 1).to(self.table.device)]
        return torch.where(off.to(rows.device)[:, None, None], self.zero, rows)

    def __call__(self, t: float) -> torch.Tensor:
        """The noise at time ``t``, shape ``(B, size)``."""
        i = math.floor(t / self.hold + 1e-9)
        if t >= self.until - 1e-12 or i < 0:
            return self.zero
        return self.table[i]
