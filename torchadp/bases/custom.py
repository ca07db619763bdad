"""A basis from a user function (the paper's regressor ``f(x)`` is one)."""

from __future__ import annotations

from typing import Callable

import torch

from .base import Basis


class Custom(Basis):
    """Features given by a user callable ``fn: (B, n) -> (B, F)``.

    ``fn`` must use torch operations on its input so that the Jacobian can be
    taken by :mod:`torch.func`; pass ``jacobian`` to give a closed form instead.

    Parameters
    ----------
    fn : callable
        Maps a ``(B, n)`` tensor to a ``(B, F)`` tensor.
    n_inputs : int
        Input dimension ``n``.
    names : list of str
        One name per feature; ``F = len(names)``.
    jacobian : callable, optional
        Maps ``(B, n)`` to the ``(B, F, n)`` Jacobian.

    Examples
    --------
    The regressor of the paper's example (42):

    >>> import torch
    >>> f = Custom(lambda x: torch.stack([x[:, 1], x[:, 1] * (torch.cos(2 * x[:, 0]) + 2) ** 2,
    ...                                   torch.cos(2 * x[:, 0])], dim=-1),
    ...            n_inputs=2, names=["x2", "x2 (cos 2x1 + 2)^2", "cos 2x1"])
    >>> f(torch.zeros(1, 2)).tolist()
    [[0.0, 0.0, 1.0]]
    """

    def __init__(self, fn: Callable[[torch.Tensor], torch.Tensor], n_inputs: int,
                 names: list[str], jacobian: Callable[[torch.Tensor], torch.Tensor] | None = None):
        super().__init__(n_inputs)
        if not callable(fn):
            raise ValueError(f"fn must be callable, got {type(fn).__name__}")
        if jacobian is not None and not callable(jacobian):
            raise ValueError(f"jacobian must be callable or None, got {type(jacobian).__name__}")
        names = list(names)
        if not names or not all(isinstance(n, str) for n in names):
            raise ValueError(f"names must be a non-empty list of strings, got {names!r}")
        self.fn, self.jacobian_fn, self.names = fn, jacobian, names
        self.n_features = len(names)

    def _features(self, x):
        out = self.fn(x)
        if out.shape != (x.shape[0], self.n_features):
            raise ValueError(
                f"fn returned shape {tuple(out.shape)}, expected ({x.shape[0]}, {self.n_features})")
        return out

    def _jacobian(self, x):
        if self.jacobian_fn is None:
            return super()._jacobian(x)
        return self.jacobian_fn(x)

    def feature_names(self, input_names=None):
        self._input_names(input_names)
        return list(self.names)
