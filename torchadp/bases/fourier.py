"""Fixed random Fourier features."""

from __future__ import annotations

import math

import torch

from ..compile import small
from ..utils.validation import positive_tensor
from .base import Basis


class RandomFourier(Basis):
    """``phi(x) = sqrt(2 / F) cos(Omega x + b)``, with ``Omega`` and ``b`` drawn once.

    ``Omega ~ N(0, 1 / lengthscale^2)`` entrywise and ``b ~ U[0, 2 pi)``, from a
    ``torch.Generator`` seeded with ``seed``: the same seed gives the same
    features. Both are buffers. Closed-form Jacobian
    ``-sqrt(2 / F) sin(Omega x + b) Omega``.

    Parameters
    ----------
    n_inputs : int
        Input dimension ``n``.
    n_features : int
        Number of features ``F``.
    lengthscale : float, default 1.0
        Length scale of the Gaussian kernel the features approximate (> 0).
    seed : int, default 0
        Seed of the draw.
    """

    def __init__(self, n_inputs: int, n_features: int, lengthscale: float = 1.0, seed: int = 0):
        super().__init__(n_inputs)
        if isinstance(n_features, bool) or not isinstance(n_features, int) or n_features < 1:
            raise ValueError(f"n_features must be a positive integer, got {n_features!r}")
        ls = positive_tensor("lengthscale", lengthscale, "a scalar")
        if ls.ndim != 0:
            raise ValueError(f"lengthscale must be a scalar, got shape {tuple(ls.shape)}")
        g = torch.Generator().manual_seed(int(seed))
        dtype = torch.get_default_dtype()
        self.n_features = n_features
        self.lengthscale, self.seed = float(ls), int(seed)
        self.register_buffer("frequencies",
                             torch.randn(n_features, n_inputs, generator=g, dtype=dtype) / ls)
        self.register_buffer("phases", 2 * math.pi * torch.rand(n_features, generator=g, dtype=dtype))

    def _angles(self, x):
        # elementwise in a graph: a library product there keeps a package's temporaries off
        # the stack (torchadp.compile.inductor)
        return small.linear(x, self.frequencies) + self.phases

    def _features(self, x):
        return math.sqrt(2.0 / self.n_features) * torch.cos(self._angles(x))

    def _jacobian(self, x):
        s = torch.sin(self._angles(x))  # (B, F)
        return -math.sqrt(2.0 / self.n_features) * s[..., None] * self.frequencies

    def feature_names(self, input_names=None):
        self._input_names(input_names)
        return [f"rff{i}" for i in range(self.n_features)]

    def extra_repr(self):
        return (f"n_inputs={self.n_inputs}, n_features={self.n_features}, "
                f"lengthscale={self.lengthscale}, seed={self.seed}")
