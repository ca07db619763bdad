"""The basis contract: identifier regressors ``f(x)`` and critic bases ``Phi(e)``; ``a + b``."""

from __future__ import annotations

import torch
from torch import nn
from torch.func import jacrev, vmap


class Basis(nn.Module):
    """A fixed feature map ``R^n -> R^F``, batch-first.

    This is the extension point for both the identifier's regressor ``f(x)`` of
    eq. (3) and the critic's activation vector ``Phi(e)`` of eq. (25).

    Contract for a subclass:

    * call ``super().__init__(n_inputs)``;
    * implement :meth:`_features` mapping ``(B, n) -> (B, F)`` with torch
      operations only (so :mod:`torch.func` can differentiate it);
    * set :attr:`n_features` and implement :meth:`feature_names`;
    * keep any fixed tensors (centres, frequencies) as buffers, so they follow
      ``.to()`` and ``state_dict()``.

    :meth:`jacobian` (``grad Phi`` of eq. (26), shape ``(B, F, n)``) is computed
    by ``vmap(jacrev(...))``; a family overrides :meth:`_jacobian` with a closed
    form when that is cheaper. ``a + b`` concatenates two bases.

    A basis that follows the state (:class:`~torchadp.bases.StateFollowing`)
    also overrides :meth:`_local_features`: its features of ``y`` with the
    kernels placed for the state ``x``. Its Jacobian is then the derivative in
    ``y`` at ``y = x``, the kernels held where ``x`` put them (what the control
    (28) and the HJB relation (33) use), not the derivative of ``features(x)``.

    Parameters
    ----------
    n_inputs : int
        Dimension ``n`` of the input vector.
    """

    n_features: int

    def __init__(self, n_inputs: int):
        super().__init__()
        if isinstance(n_inputs, bool) or not isinstance(n_inputs, int) or n_inputs < 1:
            raise ValueError(f"n_inputs must be a positive integer, got {n_inputs!r}")
        self.n_inputs = n_inputs

    # -- to implement -----------------------------------------------------
    def _features(self, x: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def feature_names(self, input_names: list[str] | None = None) -> list[str]:
        """Human-readable names of the ``F`` features, e.g. ``'x0^2'``."""
        raise NotImplementedError

    def _local_features(self, y: torch.Tensor, anchor: torch.Tensor) -> torch.Tensor:
        """Features of ``y (B, n)`` with the basis placed for ``anchor (B, n)``; a fixed basis
        ignores the anchor. ``features(x)`` is ``_local_features(x, x)``."""
        return self._features(y)

    # -- provided ---------------------------------------------------------
    def _input_names(self, input_names):
        if input_names is None:
            return [f"x{i}" for i in range(self.n_inputs)]
        if len(input_names) != self.n_inputs:
            raise ValueError(
                f"input_names must have {self.n_inputs} entries, got {len(input_names)}")
        return list(input_names)

    def _check(self, x: torch.Tensor) -> torch.Tensor:
        if not isinstance(x, torch.Tensor) or x.ndim != 2 or x.shape[1] != self.n_inputs:
            shape = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
            raise ValueError(
                f"{type(self).__name__} expects x of shape (B, {self.n_inputs}), got {shape}")
        return x

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Features ``(B, n) -> (B, F)``."""
        return self._features(self._check(x))

    def jacobian(self, x: torch.Tensor) -> torch.Tensor:
        """Jacobian ``d features / d x`` of shape ``(B, F, n)`` (``grad Phi``, eq. (26)); for a
        basis that follows the state, of :meth:`local_features` in ``y`` at ``y = anchor = x``."""
        return self._jacobian(self._check(x))

    def local_features(self, y: torch.Tensor, anchor: torch.Tensor) -> torch.Tensor:
        """Features ``(B, F)`` of ``y (B, n)`` with the basis placed for the states ``anchor (B, n)``
        (for a fixed basis, ``features(y)``)."""
        self._check(y)
        if self._check(anchor).shape != y.shape:
            raise ValueError(f"anchor must have the shape of y, {tuple(y.shape)}, got "
                             f"{tuple(anchor.shape)}")
        return self._local_features(y, anchor)

    def quadratic_form(self) -> torch.Tensor | None:
        """``T (F, n, n)`` with ``features(x)_f = x^T T_f x`` for every ``x``, or None.

        A basis of quadratic forms (``V(e) = e^T M e``, as in LQR) says so here;
        then ``W^T grad Phi(e) = e^T (M + M^T)`` with ``M = sum_f W_f T_f``, one
        product where the Jacobian takes several (the policy improvement's
        rollouts use it). None by default: not known to be one.
        """
        return None

    def linear_map(self) -> tuple["Basis", torch.Tensor | None]:
        """``(inner, M)`` with ``features(x) = inner(x) @ M`` for every ``x``; ``(self, None)`` by default.

        A basis that maps other features linearly (:class:`~torchadp.bases.Whitened`)
        says so here, so that a model ``C^T features(x)`` evaluated many times
        (the policy improvement's rollouts) takes ``(M C)^T inner(x)``: the
        map goes into the weights once, not into every evaluation.
        """
        return self, None

    def _jacobian(self, x: torch.Tensor) -> torch.Tensor:
        def single(yi, anchor):  # d/dy at y = anchor, the basis held where the anchor put it
            return self._local_features(yi.unsqueeze(0), anchor.unsqueeze(0)).squeeze(0)

        return vmap(jacrev(single))(x, x)

    def __add__(self, other: "Basis") -> "Basis":
        return Concatenated(self, other)

    def extra_repr(self) -> str:
        return f"n_inputs={self.n_inputs}, n_features={self.n_features}"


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

    def _local_features(self, y, anchor):
        return torch.cat([p._local_features(y, anchor) for p in self.parts], dim=-1)

    def _jacobian(self, x):
        return torch.cat([p._jacobian(x) for p in self.parts], dim=-2)

    def feature_names(self, input_names=None):
        return [name for p in self.parts for name in p.feature_names(input_names)]

    def quadratic_form(self):
        forms = [p.quadratic_form() for p in self.parts]
        return None if any(T is None for T in forms) else torch.cat(forms)
