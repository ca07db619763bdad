"""An input gain known only roughly: the box it is learnt in, and the regressor rows that learn it."""

from __future__ import annotations

import math

import torch

from ..bases import Basis
from ..utils import validation as check


class InputGainSet:
    r"""Where a learnt input matrix ``B_hat`` may lie: the box ``lower <= B_hat <= upper``, entrywise.

    Given to :class:`~torchadp.Identifier` (``input_set=``), it makes the
    identifier learn ``B_hat`` beside ``C_hat``, starting at the nominal
    ``B`` the identifier is given, which must lie in the box. An entry with
    ``lower = upper`` is known (a structural zero, say). The box must hold no
    singular matrix, so that the steady-state control (18)'s ``B_hat^+`` stays
    bounded. That is checked by a sufficient test. Let ``R`` be the box's
    entrywise radius around the nominal ``B``. Then every ``Delta = B_hat - B``
    in the box has ``|Delta| <= R`` entrywise, so ``||Delta||_2 <= ||R||_2``
    (the spectral norm grows with the entries' sizes). The test asks
    ``||R||_2 < sigma_min(B)``, and by Weyl's inequality every ``B_hat`` of the
    box then has full column rank.
    For an actuator's sign-definite entries a box that excludes zero also
    keeps each entry's sign.

    Parameters
    ----------
    lower, upper : array-like (n, m)
    """

    def __init__(self, lower, upper):
        self.lower = check.matrix("lower", lower, (None, None))
        self.upper = check.matrix("upper", upper, tuple(self.lower.shape))
        if not bool((self.lower <= self.upper).all()):
            raise ValueError("lower must not exceed upper in any entry")

    @classmethod
    def relative(cls, B, fraction: float) -> "InputGainSet":
        """The box ``B -+ fraction |B|``: each entry known to ``fraction`` of itself (zeros exact)."""
        fraction = check.positive_float("fraction", fraction)
        if fraction >= 1:
            raise ValueError(f"fraction must be below 1 (the box would reach zero), got {fraction}")
        B = check.matrix("B", B, (None, None))
        return cls(B - fraction * B.abs(), B + fraction * B.abs())

    def checked_for(self, B: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(lower, upper)`` in ``B``'s dtype and device; ``ValueError`` unless ``B`` fits (see above)."""
        lower, upper = (v.to(B) for v in (self.lower, self.upper))
        if lower.shape != B.shape:
            raise ValueError(f"input_set must be of the input matrix's shape {tuple(B.shape)}, "
                             f"got {tuple(lower.shape)}")
        if not bool(((lower <= B) & (B <= upper)).all()):
            raise ValueError("input_set must hold the nominal B (lower <= B <= upper)")
        radius = torch.linalg.matrix_norm(torch.maximum(B - lower, upper - B), ord=2)
        sigma = torch.linalg.svdvals(B)[-1]
        if not bool(radius < sigma):
            raise ValueError(f"input_set's entrywise radius around the nominal B has spectral "
                             f"norm {float(radius):.4g}, not less than B's smallest singular "
                             f"value {float(sigma):.4g}: it may hold a singular input matrix")
        return lower, upper


class InputRows(Basis):
    """A regressor with ``m`` zero features after its own: the rows of ``C_hat`` that learn ``B``.

    With an input gain to learn, the regression (11) is ``y = C^T f_f + D^T
    u_f`` with ``D = (B - B_nom)^T`` and ``y`` formed with the nominal
    ``B_nom``: the regressor of the joint estimate ``[C; D]`` is ``[f_f;
    u_f]``. These features are ``[f(x); 0]``: ``C_hat^T f(x)`` (the drift)
    then reads the first ``p`` rows alone, and the identifier puts ``u_f``
    into the last ``m`` entries of its regression sample.
    """

    def __init__(self, regressor: Basis, m: int):
        super().__init__(regressor.n_inputs)
        self.regressor, self.m = regressor, m
        self.n_features = regressor.n_features + m

    def _features(self, x):
        f = self.regressor._features(x)
        return torch.cat([f, f.new_zeros(*f.shape[:-1], self.m)], -1)

    def _jacobian(self, x):
        J = self.regressor._jacobian(x)
        return torch.cat([J, J.new_zeros(J.shape[0], self.m, J.shape[2])], -2)

    def feature_names(self, input_names=None):
        return self.regressor.feature_names(input_names) + [f"u{j} (B row)" for j in range(self.m)]

    def quadratic_form(self):
        return None


def estimate_bounds(p: int, n: int, B: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor):
    """``{'lower', 'upper'}`` of the joint estimate ``[C; D]`` ``(p + m, n)``: ``C`` free, ``D`` in the box."""
    inf = torch.full((p, n), math.inf, dtype=B.dtype, device=B.device)
    return {"lower": torch.cat([-inf, (lower - B).mT]), "upper": torch.cat([inf, (upper - B).mT])}
