"""The plant's half of the simulated loop: its integration, the measurement and the signals on the grid."""

from __future__ import annotations

from typing import Callable

import torch

from ..utils import validation as check
from .reference import check_signal, on_grid, on_times
from .step import rk4_step


def _rows(table, idx):
    """``table[idx]`` of a ``(K, B, .)`` time table, as ``(len(idx), 1, .)`` if shared by all runs."""
    return table[idx, :1] if table.shape[1] > 1 and table.stride(1) == 0 else table[idx]


class SimulatedPlant:
    """The true plant of a simulated run, and what the loop feeds the controller at each sample.

    Holds the true state ``x`` (RK4 over each hold interval, :meth:`move`), the
    measurement noise, the probing, and the reference's tables on the whole
    sample grid (:meth:`inputs` of one sample, :meth:`chunk_inputs` of many).

    Parameters
    ----------
    plant : callable
        True dynamics ``(x (B, n), u (B, m)) -> x_dot (B, n)``.
    x0 : array-like (n,) or (B, n)
    N : int
        Samples of the run after the first; ``dt`` the sample step.
    reference, measurement_noise, probing
        As for :class:`~torchadp.OnlineLoop`.
    identifier : Identifier
        Gives the batch, the sizes, the dtype and device, and ``f(xd)``.
    """

    def __init__(self, plant: Callable, x0, N: int, dt: float, reference: Callable,
                 measurement_noise, probing, identifier):
        ident = identifier
        dtype, device = ident.A.dtype, ident.A.device
        B, n, m = ident.batch_size, ident.n, ident.m
        if isinstance(x0, torch.Tensor) and (x0.dtype, x0.device) != (dtype, device):
            raise ValueError(f"x0 is {x0.dtype} on {x0.device} but the controller is {dtype} on "
                             f"{device}; move one of them")
        self.x = check.batched("x0", x0, B, (n,), dtype=dtype, device=device)
        self.dynamics, self.N, self.dt, self.n, self.m = plant, N, dt, n, m
        self.measurement_noise, self.probing = measurement_noise, probing
        ts = torch.arange(N + 1, dtype=torch.float64) * dt
        self.ts = ts
        self.ref = on_grid(reference, ident.regressor, ts, B, n, dtype, device)
        self.feedforward = on_grid(reference, ident.regressor, ts + 0.5 * dt, B, n, dtype, device)
        for name, sig, width in (("measurement_noise", measurement_noise, n),
                                 ("probing", probing, m)):
            if sig is not None:
                check_signal(name, sig, B, width, dtype, device)

    def move(self, u, noise=None):
        """``(x, xm)``: the plant over one hold interval with ``u`` held, and its measurement ``x + noise``."""
        self.x = rk4_step(self.dynamics, self.x, u, self.dt)
        return self.x, (self.x if noise is None else self.x + noise)

    def inputs(self, i: int) -> tuple:
        """``(noise, probe, ref, feedforward)`` of sample ``i`` (None where the run has none).

        The probing is held over the coming interval: its value at the middle,
        as the feed-forward's, follows the continuous signal to ``O(dt^2)``.
        """
        t = i * self.dt
        noise = None if self.measurement_noise is None else self.measurement_noise(t)
        probe = None if self.probing is None else self.probing(t + 0.5 * self.dt)
        return (noise, probe, tuple(r[i] for r in self.ref),
                tuple(r[i] for r in self.feedforward))

    def chunk_inputs(self, first: int, count: int, K: int) -> dict:
        """The inputs of samples ``first .. first + count - 1``, padded to ``K`` samples."""
        device = self.x.device
        steps = torch.arange(first, first + K).clamp(max=self.N)
        idx = steps.to(device)
        # a reference shared by all runs stays (K, 1, .): the graph broadcasts it
        inputs = {"ref": tuple(_rows(r, idx) for r in self.ref),
                  "feedforward": tuple(_rows(r, idx) for r in self.feedforward),
                  "active": torch.arange(K, device=device) < count}
        ts = steps.to(torch.float64) * self.dt
        for name, source, offset in (("noise", self.measurement_noise, 0.0),
                                     ("probe", self.probing, 0.5 * self.dt)):
            if source is not None:  # none: the step adds nothing
                inputs[name] = on_times(source, ts + offset)
        return inputs
