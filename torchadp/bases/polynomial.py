"""Monomial features, the usual critic basis (e.g. ``Phi(e) = [e1^2, e1 e2, e2^2]``)."""

from __future__ import annotations

from itertools import combinations_with_replacement

import torch

from .base import Basis


class Polynomial(Basis):
    """All monomials of the inputs with total degree in ``[min_degree, degree]``.

    Monomials are ordered by degree, then lexicographically, so
    ``Polynomial(2, degree=2, min_degree=2)`` is ``[x0^2, x0 x1, x1^2]``, the
    critic basis of the paper's example (Section V). The Jacobian is the
    closed form ``d/dx_j prod_i x_i^a_i = a_j x^(a - e_j)``: each entry a
    product of gathered inputs, all ``F n`` of them in one gather and one
    product (eagerly 6 operations, where a sum over the factors took 25).

    Parameters
    ----------
    n_inputs : int
        Input dimension ``n``.
    degree : int
        Highest total degree (>= 1).
    min_degree : int, default 1
        Lowest total degree; 1 leaves out the constant, which carries no
        information for a value function or its gradient.
    cross_terms : bool, default True
        If False, keep only pure powers ``x_i^d`` (``interactions=1``).
    interactions : int or None, default None
        Keep only monomials of at most this many distinct inputs: 1 is an
        additive basis (``sum_i g_i(x_i)``), 2 a pairwise one
        (``sum_ij g_ij(x_i, x_j)``), whose count grows as ``n^2 degree^2``
        where all monomials grow as ``n^degree``; None: no limit. At ``n = 16``,
        degree 3: 968 monomials, 408 pairwise, 48 additive.

    Examples
    --------
    >>> Polynomial(2, degree=2, min_degree=2).feature_names(["e1", "e2"])
    ['e1^2', 'e1 e2', 'e2^2']
    >>> Polynomial(3, degree=2, interactions=1).feature_names()
    ['x0', 'x1', 'x2', 'x0^2', 'x1^2', 'x2^2']
    """

    def __init__(self, n_inputs: int, degree: int = 2, min_degree: int = 1,
                 cross_terms: bool = True, interactions: int | None = None):
        super().__init__(n_inputs)
        if interactions is not None and (isinstance(interactions, bool) or not isinstance(
                interactions, int) or interactions < 1):
            raise ValueError(f"interactions must be a positive integer or None, got "
                             f"{interactions!r}")
        most = 1 if not cross_terms else interactions or n_inputs
        for name, value in (("degree", degree), ("min_degree", min_degree)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"{name} must be a non-negative integer, got {value!r}")
        if degree < 1 or min_degree > degree:
            raise ValueError(
                f"need 1 <= degree and min_degree <= degree, got degree={degree}, "
                f"min_degree={min_degree}")
        exponents = []
        for d in range(min_degree, degree + 1):
            for combo in combinations_with_replacement(range(n_inputs), d):
                if len(set(combo)) > most:
                    continue
                row = [0] * n_inputs
                for i in combo:
                    row[i] += 1
                exponents.append(row)
        self.degree, self.min_degree, self.cross_terms = degree, min_degree, cross_terms
        self.interactions = interactions
        self.n_features = len(exponents)
        E = torch.tensor(exponents, dtype=torch.get_default_dtype())
        self.register_buffer("exponents", E)  # (F, n)
        # each monomial as the indices of its factors, padded with n (a constant 1): products
        # of gathered entries cost O(F degree) where powers of every input would be O(F n)
        factors = [[i for i, a in enumerate(row) for _ in range(a)] for row in exponents]
        self.register_buffer("factors", torch.tensor(
            [f + [n_inputs] * (degree - len(f)) for f in factors], dtype=torch.long))  # (F, D)
        # entry (f, j) of the Jacobian: a_fj times the factors of monomial f less one x_j (where
        # a_fj = 0 the factors do not matter), padded to degree - 1
        lowered, coefficients = [], []
        for row, f in zip(exponents, factors):
            for j in range(n_inputs):
                rest = [i for k, i in enumerate(f) if k != (f.index(j) if row[j] else -1)]
                lowered.append((rest + [n_inputs] * degree)[:degree - 1])
                coefficients.append(float(row[j]))
        self.register_buffer("jacobian_factors", torch.tensor(
            lowered, dtype=torch.long).reshape(len(exponents) * n_inputs, degree - 1))
        self.register_buffer("jacobian_coefficients", torch.tensor(coefficients))  # (F n,)

    @staticmethod
    def _padded(x):  # the inputs and a constant 1, the padding factor
        return torch.cat([x, torch.ones_like(x[:, :1])], dim=1)

    def _features(self, x):
        return self._padded(x)[:, self.factors].prod(-1)  # (B, F, D) gathered, multiplied

    def _jacobian(self, x):
        entries = self._padded(x)[:, self.jacobian_factors].prod(-1) * self.jacobian_coefficients
        return entries.view(x.shape[0], self.n_features, self.n_inputs)

    def quadratic_form(self):
        """``T (F, n, n)``, ``x^T T_f x`` = monomial ``f``, when every monomial has degree 2."""
        if self.min_degree != 2 or self.degree != 2:
            return None
        F, n = self.factors.shape[0], self.n_inputs
        T = self.exponents.new_zeros(F, n, n)
        T[torch.arange(F), self.factors[:, 0], self.factors[:, 1]] = 1.0
        return T

    def feature_names(self, input_names=None):
        names = self._input_names(input_names)
        out = []
        for row in self.exponents.tolist():
            parts = [names[i] if int(a) == 1 else f"{names[i]}^{int(a)}"
                     for i, a in enumerate(row) if a]
            out.append(" ".join(parts) if parts else "1")
        return out

    def extra_repr(self):
        return (f"n_inputs={self.n_inputs}, degree={self.degree}, "
                f"min_degree={self.min_degree}, cross_terms={self.cross_terms}, "
                f"interactions={self.interactions}")
