"""Concatenation of bases (``a + b``)."""

from __future__ import annotations

import torch
from torch import nn

from .base import Basis


class Concatenated(Basis):
    """Features of several bases side by side: ``[a(x), b(x), ...]``.

    Built by ``a + b``; nested sums are flattened. Each part keeps its own
    Jacobian (closed form or autograd).
    """

    def __init__(self, *parts: Basis):
        flat = []
        for part in parts:
            if not isinstance(part, Basis):
                raise ValueError(f"can only concatenate Basis objects, got {type(part).__name__}")
            flat.extend(part.parts if isinstance(part, Concatenated) else [part])
        n = {p.n_inputs for p in flat}
        if len(n) != 1:
            raise ValueError(f"bases to concatenate must share n_inputs, got {sorted(n)}")
        super().__init__(flat[0].n_inputs)
        self.parts = nn.ModuleList(flat)
        self.n_features = sum(p.n_features for p in flat)

    def _features(self, x):
        return torch.cat([p._features(x) for p in self.parts], dim=-1)

    def _jacobian(self, x):
        return torch.cat([p._jacobian(x) for p in self.parts], dim=-2)

    def feature_names(self, input_names=None):
        return [name for p in self.parts for name in p.feature_names(input_names)]

    def quadratic_form(self):
        forms = [p.quadratic_form() for p in self.parts]
        return None if any(T is None for T in forms) else torch.cat(forms)
