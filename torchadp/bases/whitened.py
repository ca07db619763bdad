"""Features conditioned for the laws: a basis whitened on a sample of states."""

from __future__ import annotations

import torch

from ..compile import small
from ..utils.validation import positive_float
from .base import Basis


class Whitened(Basis):
    """``psi(x) = phi(x) M``: the features of ``basis`` with an identity second moment on ``states``.

    The PEE law (7) converges at a rate set by ``lambda_min(P1)``, the
    smallest eigenvalue of the regressor's filtered second moment. Many
    generic features (random Fourier features over several states, RBFs,
    monomials on a small region) are nearly collinear where a run goes, so
    ``P1`` is ill-conditioned and some directions take ages. ``Whitened``
    maps them linearly so that their second moment on a sample of states is
    the identity: with ``G = mean phi(x)^T phi(x)`` over ``states``
    and its eigenpairs ``G = V diag(lam) V^T``, ``M = V_k diag(lam_k)^(-1/2)``
    over the eigenvalues ``lam_k > rtol lam_max``; directions below are dropped
    (``n_features`` is their count), so collinear features cost nothing.

    The map is linear in the features (no centring), so the whitened basis
    spans what ``basis`` spans on the kept directions: a model
    ``C^T phi(x)`` is ``C'^T psi(x)`` with ``C' = M^+ C``. The Jacobian is
    ``M^T grad phi``. ``M`` is a buffer, computed once from ``states``.

    Parameters
    ----------
    basis : Basis
        The features to condition.
    states : Tensor (S, n)
        States to whiten on: where the run is expected to go (a sample of
        the reference's tube or of a box around it).
    rtol : float, default 1e-10
        Eigenvalues of ``G`` at or below ``rtol * lam_max`` are dropped.

    Examples
    --------
    >>> import torch
    >>> from torchadp.bases import Polynomial
    >>> x = torch.randn(1000, 2, dtype=torch.float64) * torch.tensor([1.0, 0.01])
    >>> w = Whitened(Polynomial(2, degree=1), x)
    >>> G = w(x).T @ w(x) / len(x)
    >>> torch.allclose(G, torch.eye(2, dtype=torch.float64))
    True
    """

    def __init__(self, basis: Basis, states: torch.Tensor, rtol: float = 1e-10):
        if not isinstance(basis, Basis):
            raise ValueError(f"basis must be a Basis, got {type(basis).__name__}")
        super().__init__(basis.n_inputs)
        self.rtol = positive_float("rtol", rtol)
        if not isinstance(states, torch.Tensor) or states.ndim != 2 or \
                states.shape[1] != basis.n_inputs or len(states) < 1:
            shape = tuple(states.shape) if isinstance(states, torch.Tensor) else \
                type(states).__name__
            raise ValueError(f"states must be a (S, {basis.n_inputs}) tensor with S >= 1, got "
                             f"{shape}")
        if not torch.isfinite(states).all():
            raise ValueError("states must be finite")
        self.basis = basis
        with torch.no_grad():
            phi = basis(states)
            lam, V = torch.linalg.eigh(phi.mT @ phi / len(states))
            keep = lam > self.rtol * lam[-1].clamp(min=0)
            if not bool(keep.any()):
                raise ValueError("the features are zero on every one of the states: nothing to "
                                 "whiten")
        self.register_buffer("map", (V[:, keep] * lam[keep].rsqrt()).to(phi.dtype))  # (F, k)
        self.n_features = int(keep.sum())

    def _mapped(self, features):
        # elementwise in a graph (see RandomFourier); eagerly the library's product
        if small.compiling():
            return small.matmul(features.unsqueeze(-2), self.map).squeeze(-2)
        return features @ self.map

    def _features(self, x):
        return self._mapped(self.basis._features(x))

    def _local_features(self, y, anchor):
        return self._mapped(self.basis._local_features(y, anchor))

    def _jacobian(self, x):
        return small.matmul(self.map.mT, self.basis._jacobian(x))  # (eagerly map^T @ J)

    def linear_map(self):
        inner, M = self.basis.linear_map()
        return inner, self.map if M is None else M @ self.map

    def feature_names(self, input_names=None):
        self.basis.feature_names(input_names)  # checks the names
        return [f"white{i}" for i in range(self.n_features)]

    def extra_repr(self):
        return f"n_inputs={self.n_inputs}, n_features={self.n_features}, rtol={self.rtol}"
