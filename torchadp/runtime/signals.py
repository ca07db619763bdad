"""Measurement noise and probing signals, drawn once and replayed by time."""

from __future__ import annotations

import math

import torch

from ..utils import validation as check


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
        check.batch_shape("shape", shape, "size")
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


def _fade_settings(until, fade_time) -> tuple:
    """Checked ``(until, fade_time)``: ``until`` None or > 0, ``0 < fade_time <= until``."""
    fade_time = check.positive_float("fade_time", fade_time)
    until = None if until is None else check.positive_float("until", until)
    if until is not None and fade_time > until:
        raise ValueError(f"fade_time must be at most until ({until}), got {fade_time!r}")
    return until, fade_time


def _fade(t: torch.Tensor, until, fade: float) -> torch.Tensor:
    """1 before ``until - fade``, a half-cosine down to 0 at ``until``, 0 after."""
    if until is None:
        return torch.ones_like(t)
    s = ((t - (until - fade)) / fade).clamp(0, 1)
    return 0.5 * (1 + torch.cos(math.pi * s))


class SumOfSinusoids:
    """A probing signal on the input: a sum of sinusoids per channel, faded out smoothly.

    ``u_probe[b, j](t) = amplitude / F * sum_k sin(w_k t + phi[b, j, k]) * fade(t)``
    with ``F`` distinct frequencies ``w_k`` (the same for every run) and phases
    ``phi`` drawn per run and channel from ``seed``, so ``|u_probe| <= amplitude``
    and the runs of a batch are excited independently. A sum of ``F``
    sinusoids excites up to ``2F`` directions of a regressor: for a critic
    basis of size ``l``, ``F >= l`` leaves a margin. ``fade`` goes from 1 to 0
    over ``[until - fade_time, until]`` (a half cosine), so the plant sees no
    step when the probing ends.

    Parameters
    ----------
    amplitude : float
        Bound on each channel (>= 0).
    shape : tuple (B, m)
        Batch size and number of inputs.
    frequencies : array-like (F,), optional
        In rad/s, distinct and > 0. Default: ``n_frequencies`` of them spread
        log-uniformly over ``[0.5, 10]`` rad/s, jittered from ``seed``.
    n_frequencies : int, optional
        How many when ``frequencies`` is not given; default 8.
    seed : int
    until : float, optional
        The probing is zero from this time on; None: never ends.
    fade_time : float, default 1.0
        Length of the fade-out (> 0, at most ``until``).
    dtype, device : optional

    Examples
    --------
    >>> import torch
    >>> probe = SumOfSinusoids(0.5, (2, 1), n_frequencies=3, seed=0, until=4.0)
    >>> probe(0.3).shape, float(probe(5.0).abs().max())
    (torch.Size([2, 1]), 0.0)
    >>> bool(probe(1.0).abs().max() <= 0.5)
    True
    """

    def __init__(self, amplitude: float, shape: tuple, frequencies=None,
                 n_frequencies: int | None = None, seed: int = 0, until: float | None = None,
                 fade_time: float = 1.0, dtype=None, device=None):
        if isinstance(amplitude, bool) or not isinstance(amplitude, (int, float)) or not (
                math.isfinite(amplitude) and amplitude >= 0):
            raise ValueError(f"amplitude must be a finite number >= 0, got {amplitude!r}")
        check.batch_shape("shape", shape, "m")
        self.until, self.fade_time = _fade_settings(until, fade_time)
        dtype = dtype or torch.get_default_dtype()
        g = torch.Generator().manual_seed(int(seed))
        if frequencies is None:
            count = 8 if n_frequencies is None else n_frequencies
            if isinstance(count, bool) or not isinstance(count, int) or count < 1:
                raise ValueError(f"n_frequencies must be a positive integer, got {count!r}")
            edges = torch.linspace(math.log(0.5), math.log(10.0), count + 1, dtype=torch.float64)
            jitter = torch.rand(count, generator=g, dtype=torch.float64)
            w = torch.exp(edges[:-1] + jitter * (edges[1:] - edges[:-1]))
        else:
            w = torch.as_tensor(frequencies, dtype=torch.float64).flatten()
            if w.numel() == 0 or not torch.isfinite(w).all() or (w <= 0).any() or len(
                    set(w.tolist())) != w.numel():
                raise ValueError(f"frequencies must be distinct, finite and > 0, got "
                                 f"{frequencies!r}")
        phases = 2 * math.pi * torch.rand(*shape, w.numel(), generator=g, dtype=torch.float64)
        self.amplitude, self.shape, self.seed = float(amplitude), tuple(shape), int(seed)
        self.frequencies = w.to(dtype=dtype, device=device)
        self.phases = phases.to(dtype=dtype, device=device)

    def on_grid(self, t: torch.Tensor) -> torch.Tensor:
        """The signal at each time of ``t (K,)``, shape ``(K, B, m)``."""
        t = torch.as_tensor(t, dtype=self.phases.dtype, device=self.phases.device)
        waves = torch.sin(t[:, None, None, None] * self.frequencies + self.phases)
        scale = self.amplitude / self.frequencies.numel() * _fade(t, self.until, self.fade_time)
        return waves.sum(-1) * scale[:, None, None]

    def __call__(self, t: float) -> torch.Tensor:
        """The signal at time ``t``, shape ``(B, m)``."""
        return self.on_grid(torch.tensor([float(t)], dtype=torch.float64))[0]

    def state_dict(self) -> dict:
        """What rebuilds the signal (it is a function of time: there is no other state)."""
        return {"frequencies": self.frequencies, "phases": self.phases}

    def load_state_dict(self, state: dict) -> None:
        if state["phases"].shape != self.phases.shape:
            raise ValueError(f"state holds phases of shape {tuple(state['phases'].shape)}, "
                             f"this signal has {tuple(self.phases.shape)}")
        self.frequencies = state["frequencies"].to(self.frequencies)
        self.phases = state["phases"].to(self.phases)


class VamvoudakisLewisProbe:
    """The probing signal of Vamvoudakis and Lewis (2010), on every input of every run.

    ``amplitude * (sin^2(t) cos(t) + sin^2(2t) cos(0.1t) + sin^2(-1.2t) cos(0.5t)
    + sin^5(t) + sin^2(1.12t) + cos(2.4t) sin^3(2.4t))``, faded out as
    :class:`SumOfSinusoids` when ``until`` is given.

    Examples
    --------
    >>> probe = VamvoudakisLewisProbe((1, 1))
    >>> round(float(probe(1.0)), 6)
    2.972435
    """

    def __init__(self, shape: tuple, amplitude: float = 1.0, until: float | None = None,
                 fade_time: float = 1.0, dtype=None, device=None):
        check.batch_shape("shape", shape, "m")
        if isinstance(amplitude, bool) or not isinstance(amplitude, (int, float)) or not (
                math.isfinite(amplitude)):
            raise ValueError(f"amplitude must be a finite number, got {amplitude!r}")
        self.until, self.fade_time = _fade_settings(until, fade_time)
        self.shape, self.amplitude = tuple(shape), float(amplitude)
        self.dtype, self.device = dtype or torch.get_default_dtype(), device

    def on_grid(self, t: torch.Tensor) -> torch.Tensor:
        """The signal at each time of ``t (K,)``, shape ``(K, B, m)``."""
        t = torch.as_tensor(t, dtype=self.dtype, device=self.device)
        s = torch.sin
        v = (s(t) ** 2 * torch.cos(t) + s(2 * t) ** 2 * torch.cos(0.1 * t)
             + s(-1.2 * t) ** 2 * torch.cos(0.5 * t) + s(t) ** 5 + s(1.12 * t) ** 2
             + torch.cos(2.4 * t) * s(2.4 * t) ** 3)
        v = self.amplitude * v * _fade(t, self.until, self.fade_time)
        return v[:, None, None].expand(-1, *self.shape).clone()

    def __call__(self, t: float) -> torch.Tensor:
        """The signal at time ``t``, shape ``(B, m)``."""
        return self.on_grid(torch.tensor([float(t)], dtype=torch.float64))[0]
