"""Gaussian radial basis functions."""

from __future__ import annotations

import torch

from ..compile import small
from ..utils.validation import positive_tensor
from .base import Basis


class GaussianRBF(Basis):
    """``phi_i(x) = exp(-||x - c_i||^2 / (2 sigma_i^2))`` for centres ``c_i``.

    Centres and widths are buffers (they move with ``.to()`` and are saved in
    ``state_dict``). The Jacobian is the closed form
    ``d phi_i / dx = -phi_i (x - c_i) / sigma_i^2``.

    Parameters
    ----------
    centres : array-like, shape (F, n)
        The centres ``c_i``.
    width : float or array-like of shape (F,)
        The widths ``sigma_i`` (> 0).

    See Also
    --------
    GaussianRBF.grid : centres on a regular grid.
    """

    def __init__(self, centres, width=1.0):
        c = torch.as_tensor(centres, dtype=torch.get_default_dtype())
        if c.ndim != 2 or c.shape[0] < 1 or not torch.isfinite(c).all():
            raise ValueError(f"centres must be a finite (F, n) array, got shape {tuple(c.shape)}")
        super().__init__(c.shape[1])
        w = positive_tensor("width", width, "a scalar or one per centre")
        if w.ndim > 1 or (w.ndim == 1 and w.shape[0] != c.shape[0]):
            raise ValueError(
                f"width must be a scalar or have shape ({c.shape[0]},), got {tuple(w.shape)}")
        self.n_features = c.shape[0]
        self.register_buffer("centres", c)
        self.register_buffer("width", w.expand(c.shape[0]).clone())

    @classmethod
    def grid(cls, lower, upper, points: int, width: float | None = None) -> "GaussianRBF":
        """Centres on the regular grid ``lower..upper`` with ``points`` per axis.

        ``width`` defaults to the grid spacing of the first axis.
        """
        lo = torch.as_tensor(lower, dtype=torch.get_default_dtype()).reshape(-1)
        hi = torch.as_tensor(upper, dtype=torch.get_default_dtype()).reshape(-1)
        if lo.shape != hi.shape or not (hi > lo).all():
            raise ValueError(f"need upper > lower elementwise, got lower={lower!r}, upper={upper!r}")
        if isinstance(points, bool) or not isinstance(points, int) or points < 2:
            raise ValueError(f"points must be an integer >= 2, got {points!r}")
        axes = [torch.linspace(float(a), float(b), points) for a, b in zip(lo, hi)]
        centres = torch.cartesian_prod(*axes).reshape(-1, lo.numel())
        if width is None:
            width = float(hi[0] - lo[0]) / (points - 1)
        return cls(centres, width)

    def _features(self, x):
        return self._phi(x[:, None, :] - self.centres)

    def _jacobian(self, x):
        d = x[:, None, :] - self.centres
        return -(self._phi(d) / self.width**2)[..., None] * d

    def _phi(self, d):
        """The features of the differences ``d (B, F, n)``."""
        # |d|^2 as a product with ones: a sum over the short last axis took 10 times as long
        # (89 against 8 us at B = 63, F = 64, n = 2), the most of a real-time reference block;
        # in a graph the sum, elementwise (a library product keeps temporaries off the stack)
        squared = (d * d).sum(-1) if small.compiling() else (d * d) @ d.new_ones(d.shape[-1])
        return torch.exp(-0.5 * squared / self.width**2)

    def feature_names(self, input_names=None):
        self._input_names(input_names)
        return [f"rbf{i}" for i in range(self.n_features)]
