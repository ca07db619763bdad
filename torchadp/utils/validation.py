"""Checks at the public boundary: each raises ValueError naming the argument."""

from __future__ import annotations

import math

import torch


def positive_float(name: str, value) -> float:
    """``value`` as a float that is finite and > 0."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (
            math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    return float(value)


def _float_tensor(value, dtype=None, device=None) -> torch.Tensor:
    t = torch.as_tensor(value, device=device)
    if not t.is_floating_point():
        t = t.to(torch.get_default_dtype())
    return t if dtype is None else t.to(dtype)


def _finite(name: str, t: torch.Tensor) -> torch.Tensor:
    if not torch.isfinite(t).all():
        raise ValueError(f"{name} must be finite, got non-finite entries")
    return t


def positive_tensor(name: str, value, shape_hint: str) -> torch.Tensor:
    """``value`` as a default-dtype tensor whose entries are all finite and > 0."""
    t = _float_tensor(value, torch.get_default_dtype())
    if t.numel() == 0 or not torch.isfinite(t).all() or (t <= 0).any():
        raise ValueError(f"{name} must be finite and > 0 ({shape_hint}), got {value!r}")
    return t


def matrix(name: str, value, shape: tuple, dtype=None, device=None) -> torch.Tensor:
    """``value`` as a finite float tensor of exactly ``shape`` (``None`` entries: any size).

    Always a copy: a module's buffer must not share memory with the caller's
    array (later edits to it would reach the module, and a compiled graph
    refuses constants that alias one another).
    """
    t = _float_tensor(value, dtype, device).clone()
    want = "(" + ", ".join("?" if s is None else str(s) for s in shape) + ")"
    if t.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, t.shape)):
        raise ValueError(f"{name} must have shape {want}, got {tuple(t.shape)}")
    return _finite(name, t)


def spd(name: str, value, size: int, dtype=None, device=None) -> torch.Tensor:
    """``value`` as a symmetric positive definite ``(size, size)`` tensor."""
    t = matrix(name, value, (size, size), dtype, device)
    if not torch.allclose(t, t.mT):
        raise ValueError(f"{name} must be symmetric positive definite, got a non-symmetric matrix")
    eigenvalues = torch.linalg.eigvalsh(t)
    if eigenvalues[0] <= 0:
        raise ValueError(f"{name} must be symmetric positive definite, got eigenvalues "
                         f"{eigenvalues.tolist()}")
    return t


def batched(name: str, value, batch_size: int, tail: tuple, dtype=None, device=None) -> torch.Tensor:
    """``value`` of shape ``tail`` or ``(batch_size, *tail)``, returned as the latter."""
    t = _float_tensor(value, dtype, device)
    if tuple(t.shape) == tuple(tail):
        t = t.expand(batch_size, *tail)
    elif tuple(t.shape) != (batch_size, *tail):
        raise ValueError(f"{name} must have shape {tuple(tail)} or {(batch_size, *tail)}, "
                         f"got {tuple(t.shape)}")
    return _finite(name, t).clone()


def batch_shape(name: str, shape, what: str) -> tuple:
    """``shape`` as a ``(B, size)`` tuple of positive integers (``what`` names ``size``)."""
    if len(shape) != 2 or any(isinstance(s, bool) or not isinstance(s, int) or s < 1
                              for s in shape):
        raise ValueError(f"{name} must be (B, {what}) of positive integers, got {shape!r}")
    return tuple(shape)


def positive_int(name: str, value) -> int:
    """``value`` as an int that is >= 1."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    return value


def batch_size(value) -> int:
    return positive_int("batch_size", value)


def basis_follows(name: str, basis, like: torch.Tensor) -> None:
    """Check that ``basis`` maps a ``like``-typed input to a ``like``-typed output."""
    probe = like.new_zeros(1, basis.n_inputs)
    try:
        out = basis(probe)
    except RuntimeError as err:  # e.g. buffers of another dtype or device
        raise ValueError(f"{name} cannot take a {like.dtype} input on {like.device}: {err}. "
                         f"Move it with .to(dtype=..., device=...)") from None
    if out.dtype != like.dtype or out.device != like.device:
        raise ValueError(f"{name} maps {like.dtype} on {like.device} to {out.dtype} on "
                         f"{out.device}; move it with .to(dtype=..., device=...)")


def input_gain(name: str, value, n: int, like: torch.Tensor):
    """``(matrix, None, m)`` for a constant ``(n, m)`` input matrix, or ``(None, g, m)``.

    A callable ``g: (B, n) -> (B, n, m)`` is a state-dependent input gain; it is
    tried on a zero state of ``like``'s dtype and device.
    """
    if not callable(value):
        B = matrix(name, value, (n, None), dtype=like.dtype, device=like.device)
        return B, None, B.shape[1]
    try:
        out = value(like.new_zeros(2, n))
    except Exception as err:  # noqa: BLE001 - any failure of the user's callable is reported
        raise ValueError(f"{name} as a callable must map a (B, {n}) state to a (B, {n}, m) "
                         f"input gain; calling it on zeros of shape (2, {n}) failed: "
                         f"{type(err).__name__}: {err}") from err
    if not isinstance(out, torch.Tensor) or out.ndim != 3 or out.shape[:2] != (2, n):
        raise ValueError(f"{name} as a callable must map a (B, {n}) state to a (B, {n}, m) "
                         f"input gain, got {tuple(getattr(out, 'shape', ()))} for B = 2")
    if (out.dtype, out.device) != (like.dtype, like.device):
        raise ValueError(f"{name} maps {like.dtype} on {like.device} to {out.dtype} on "
                         f"{out.device}")
    return None, value, out.shape[2]
