"""Boundary checks shared by the bases."""

from __future__ import annotations

import torch


def positive_tensor(name: str, value, shape_hint: str) -> torch.Tensor:
    """``value`` as a float tensor whose entries are all finite and > 0."""
    t = torch.as_tensor(value, dtype=torch.get_default_dtype())
    if t.numel() == 0 or not torch.isfinite(t).all() or (t <= 0).any():
        raise ValueError(f"{name} must be finite and > 0 ({shape_hint}), got {value!r}")
    return t
