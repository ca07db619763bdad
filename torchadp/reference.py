"""The reference on a time grid: what the controller tracks, known in advance."""

from __future__ import annotations

import torch


def on_grid(reference, regressor, ts, B, n, dtype, device) -> tuple:
    """``xd``, ``xd'`` and ``f(xd)`` on the time grid ``ts``, each ``(K, B, .)``.

    Evaluated once for many samples: the reference is known in advance, and
    one vectorised call costs less than one per step. A reference shared by
    the runs comes back expanded along the batch (no copy).
    """
    K = ts.shape[0]
    how = (f"reference must be vectorised over time: it takes the whole grid t of shape ({K},) "
           f"(the sample times, and again the mid-interval times t + dt/2) and returns "
           f"(xd, xd_dot), each ({K}, {n}) or ({K}, {B}, {n})")
    try:
        out = reference(ts.to(dtype=dtype, device=device))
        xd, xd_dot = out
    except (TypeError, ValueError, RuntimeError, IndexError) as err:
        raise ValueError(f"{how}; calling it on such a grid failed: "
                         f"{type(err).__name__}: {err}") from err
    for name, r in (("xd", xd), ("xd_dot", xd_dot)):
        if not isinstance(r, torch.Tensor) or r.shape not in ((K, n), (K, B, n)):
            raise ValueError(f"{how}; its {name} has shape {tuple(getattr(r, 'shape', ()))}")
    f_xd = regressor(xd.to(dtype).reshape(-1, n)).reshape(*xd.shape[:-1], -1)
    return tuple(r.to(dtype).unsqueeze(1).expand(K, B, r.shape[-1]) if r.ndim == 2
                 else r.to(dtype) for r in (xd, xd_dot, f_xd))


def check_signal(name: str, signal, B: int, width: int, dtype, device) -> None:
    """Raise ``ValueError`` unless ``signal(0.0)`` is a ``(B, width)`` tensor of ``dtype`` on ``device``."""
    out = signal(0.0)
    if not isinstance(out, torch.Tensor) or out.shape != (B, width) or (
            out.dtype, out.device) != (dtype, device):
        raise ValueError(f"{name}(t) must give a ({B}, {width}) {dtype} tensor on {device}, got "
                         f"{getattr(out, 'shape', type(out).__name__)} "
                         f"{getattr(out, 'dtype', '')}")


def on_times(signal, ts: torch.Tensor) -> torch.Tensor:
    """``signal`` at the times ``ts (K,)``, ``(K, B, .)``: by its ``on_grid`` if it has one."""
    if hasattr(signal, "on_grid"):
        return signal.on_grid(ts)
    return torch.stack([signal(t) for t in ts.tolist()])
