"""The parameter-estimation-error adaptive law, eqs. (5)-(7) and (34)-(38)."""

from __future__ import annotations

import math

import torch
from torch.optim import Optimizer

from ..discretize import foh_coefficients


def regressor_filter_step(P, Q, phi0, y0, phi1, y1, decay, c0, c1):
    """Exact step of the filtered regressor matrices, eqs. (5) and (34).

    ``P' = -ell P + phi phi^T`` and ``Q' = -ell Q + phi y^T``, with ``phi`` and
    ``y`` linear between the samples ``(phi0, y0)`` and ``(phi1, y1)``; the
    coefficients come from :func:`torchadp.discretize.foh_coefficients` with
    rate ``ell``. Shapes: ``P (B, p, p)``, ``Q (B, p, n)``, ``phi (B, p)``,
    ``y (B, n)``.
    """
    P = decay * P + c0 * phi0[:, :, None] * phi0[:, None, :] + c1 * phi1[:, :, None] * phi1[:, None, :]
    Q = decay * Q + c0 * phi0[:, :, None] * y0[:, None, :] + c1 * phi1[:, :, None] * y1[:, None, :]
    return P, Q


def _phi1(z):
    """``(1 - exp(-z)) / z``, with its limit 1 at ``z = 0``."""
    small = z < 1e-8
    return torch.where(small, 1 - 0.5 * z, -torch.expm1(-z) / torch.where(small, 1.0, z))


def law_step(theta, P, Q, gain_sqrt, dt):
    """Exact step of the law ``theta' = -Gamma (P theta - Q)``, eqs. (7) and (38).

    With ``Gamma = L L^T`` and ``theta = L z``, ``z' = -S z + L^T Q`` where
    ``S = L^T P L = V diag(lam) V^T`` is symmetric positive semi-definite. With
    ``P`` and ``Q`` held at their values at the end of the step, each mode of
    ``V^T z`` is a scalar linear ODE solved in closed form:
    ``exp(-lam h) z + h (1 - exp(-lam h)) / (lam h) (V^T L^T Q)``.
    Stiff modes (``lam h >> 1``) go straight to the least-squares estimate,
    unexcited modes (``lam = 0``) move only by ``h Gamma Q``; no step is unstable.

    Parameters
    ----------
    theta : Tensor (B, p, n)
    P : Tensor (B, p, p)
    Q : Tensor (B, p, n)
    gain_sqrt : float or Tensor (p, p)
        ``sqrt(Gamma)`` for a scalar gain, or the lower Cholesky factor ``L``.
    dt : float

    Returns
    -------
    theta_new : Tensor (B, p, n)
    lam : Tensor (B, p)
        Eigenvalues of ``S`` (ascending).
    """
    if isinstance(gain_sqrt, torch.Tensor):
        S = gain_sqrt.mT @ P @ gain_sqrt
        z = torch.linalg.solve_triangular(gain_sqrt, theta, upper=False)
        b = gain_sqrt.mT @ Q
    else:
        g = gain_sqrt * gain_sqrt
        S, z, b = g * P, theta / gain_sqrt, gain_sqrt * Q
    lam, V = torch.linalg.eigh(S)
    lam = lam.clamp(min=0)  # P is PSD; round-off may leave tiny negatives
    h = dt * lam
    zt = V.mT @ z
    bt = V.mT @ b
    zt = torch.exp(-h)[..., None] * zt + (dt * _phi1(h))[..., None] * bt
    z = V @ zt
    theta_new = gain_sqrt @ z if isinstance(gain_sqrt, torch.Tensor) else gain_sqrt * z
    return theta_new, lam


class ParameterEstimationError(Optimizer):
    r"""Parameter-estimation-error law for ``y = theta^T phi + error``.

    A non-gradient optimizer (like gpytorch's ``NGD``): ``step`` takes the
    regressor ``phi`` and the target ``y`` of one sample, not a loss. Its state
    holds the filtered regressor matrices

    .. math::
        P' = -\ell P + \phi \phi^T, \qquad Q' = -\ell Q + \phi y^T,
        \qquad P(0) = Q(0) = 0,

    the parameter estimation error :math:`M = P\hat\theta - Q` and the law
    :math:`\hat\theta' = -\Gamma M`. One class serves both estimators of the
    paper:

    * identifier, eqs. (5)-(7): ``theta = C_hat (p x n)``, ``phi = f_f``,
      ``y = (x - x_f)/k - A x_f - B u_f``;
    * critic, eqs. (34)-(38): ``theta = W_hat (l)``, ``phi = Xi``,
      ``y = -Theta`` (so ``Q = -Q_2`` of the paper and ``M = M_2``).

    When ``y = theta^T phi`` exactly, ``M = -P (theta - theta_hat)``
    (eqs. (12), (37)), and the error decays as fast as
    ``Gamma lambda_min(P)`` allows (Lemmas 2, 3).

    **Discretisation.** Between samples ``phi`` and ``y`` are linear (first-order
    hold) and ``P``, ``Q`` are integrated exactly (see
    :mod:`torchadp.discretize`), the same scheme as the identifier's filters (4),
    so the filtered relation (11) is kept to second order in ``dt``. The law is
    then integrated exactly with ``P``, ``Q`` held at their new values
    (:func:`law_step`). With ``Gamma lambda_max(P)`` about 3e4 (the paper's
    example), explicit Euler would need ``dt < 6e-5``; this step is stable for
    any ``dt``.

    Parameters
    ----------
    params : iterable
        Exactly one tensor, the estimate ``theta_hat``: shape ``(B, p, n)``, or
        ``(B, p)`` for a vector parameter (then ``y`` is ``(B,)``).
    gain : float or Tensor (p, p)
        Learning gain ``Gamma``: a positive scalar or a symmetric positive
        definite matrix.
    ell : float, default 1.0
        Forgetting rate ``ell > 0`` of the filtered matrices.
    lower, upper : float or Tensor, optional
        Box projection of the estimate after each step (broadcast against it),
        e.g. to keep a critic's weights in an admissible set. None: unbounded.

    Examples
    --------
    >>> import math, torch
    >>> theta = torch.zeros(1, 2, 1)
    >>> law = ParameterEstimationError([theta], gain=100.0)
    >>> for i in range(2001):
    ...     t = i * 1e-3
    ...     phi = torch.tensor([[math.sin(t), math.cos(3 * t)]])
    ...     law.step(phi, phi @ torch.tensor([[2.0], [-1.0]]), dt=1e-3)
    >>> theta.squeeze().round(decimals=2).tolist()
    [2.0, -1.0]
    """

    def __init__(self, params, gain, ell: float = 1.0, lower=None, upper=None):
        if not (isinstance(ell, (int, float)) and math.isfinite(ell) and ell > 0):
            raise ValueError(f"ell must be a finite number > 0, got {ell!r}")
        params = list(params)
        if len(params) != 1 or not isinstance(params[0], torch.Tensor):
            raise ValueError(
                f"params must hold exactly one tensor (the estimate), got {len(params)} items")
        theta = params[0]
        if theta.ndim not in (2, 3):
            raise ValueError(
                f"the estimate must have shape (B, p, n) or (B, p), got {tuple(theta.shape)}")
        p = theta.shape[1]
        gain_sqrt = self._gain_sqrt(gain, p, theta)
        super().__init__(params, dict(gain=gain, ell=float(ell), lower=lower, upper=upper))
        self._gain_sqrt_value = gain_sqrt

    @staticmethod
    def _gain_sqrt(gain, p, like):
        if isinstance(gain, (int, float)) and not isinstance(gain, bool):
            if not (math.isfinite(gain) and gain > 0):
                raise ValueError(f"gain must be finite and > 0, got {gain!r}")
            return math.sqrt(gain)
        G = torch.as_tensor(gain, dtype=like.dtype, device=like.device)
        if G.shape != (p, p) or not torch.isfinite(G).all():
            raise ValueError(f"gain must be a positive scalar or a finite ({p}, {p}) matrix, "
                             f"got shape {tuple(G.shape)}")
        if not torch.allclose(G, G.mT):
            raise ValueError("gain must be symmetric positive definite, got a non-symmetric matrix")
        L, info = torch.linalg.cholesky_ex(G)
        if info.item() != 0:
            raise ValueError("gain must be symmetric positive definite, got a matrix that is not")
        return L

    @property
    def estimate(self) -> torch.Tensor:
        """The estimated parameter ``theta_hat`` (the optimizer's one tensor)."""
        return self.param_groups[0]["params"][0]

    def _views(self, phi, y):
        """Check a sample and return ``theta (B,p,n)``, ``phi (B,p)``, ``y (B,n)``."""
        theta = self.estimate
        B, p = theta.shape[:2]
        vector = theta.ndim == 2
        y_shape = (B,) if vector else (B, theta.shape[2])
        if not isinstance(phi, torch.Tensor) or phi.shape != (B, p):
            raise ValueError(f"phi must have shape ({B}, {p}), got {_shape(phi)}")
        if not isinstance(y, torch.Tensor) or y.shape != y_shape:
            raise ValueError(f"y must have shape {y_shape}, got {_shape(y)}")
        if vector:
            return theta.unsqueeze(-1), phi, y.unsqueeze(-1)
        return theta, phi, y

    def _state(self):
        return self.state[self.estimate]

    @torch.no_grad()
    def step(self, phi: torch.Tensor, y: torch.Tensor, dt: float, update=True):
        """Advance filters and estimate by one sample interval of length ``dt``.

        The first call only records the sample: ``P`` and ``Q`` start at zero at
        that instant. Each later call integrates ``P``, ``Q`` from the previous
        sample to this one, then (if ``update``) the law over the same interval.
        ``update=False`` keeps ``P``, ``Q`` current but holds the estimate, e.g.
        to start learning only once a condition is met; a boolean tensor
        ``(B,)`` does so run by run.

        Parameters
        ----------
        phi : Tensor (B, p)
            Regressor at the new sample time.
        y : Tensor (B, n) or (B,)
            Target at the new sample time.
        dt : float
            Time since the previous sample (> 0).
        update : bool or Tensor (B,) of bool, default True
            Whether the estimate moves in this interval.
        """
        theta, phi, y = self._views(phi, y)
        state = self._state()
        if "P" not in state:
            B, p, n = theta.shape
            state["P"] = theta.new_zeros(B, p, p)
            state["Q"] = theta.new_zeros(B, p, n)
            state["lambda_min"] = theta.new_zeros(B)
        else:
            if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
                raise ValueError(f"dt must be finite and > 0, got {dt!r}")
            group = self.param_groups[0]
            decay, c0, c1 = foh_coefficients(group["ell"], float(dt))
            state["P"], state["Q"] = regressor_filter_step(
                state["P"], state["Q"], state["phi"], state["y"], phi, y, decay, c0, c1)
            mask = update if isinstance(update, torch.Tensor) else None
            if mask is not None and mask.shape != (theta.shape[0],):
                raise ValueError(f"update must be a bool or a ({theta.shape[0]},) tensor, "
                                 f"got shape {tuple(mask.shape)}")
            if mask is not None or update:
                new, lam = law_step(theta, state["P"], state["Q"], self._gain_sqrt_value, float(dt))
                if group["lower"] is not None or group["upper"] is not None:
                    new = new.clamp(min=_as(group["lower"], new), max=_as(group["upper"], new))
                if mask is not None:
                    new = torch.where(mask[:, None, None], new, theta)
                theta.copy_(new)
                state["lambda_min"] = self._lambda_min(lam, state["P"])
            else:
                state["lambda_min"] = torch.linalg.eigvalsh(state["P"])[:, 0]
        state["phi"], state["y"] = phi.clone(), y.clone()

    def _lambda_min(self, lam, P):
        if isinstance(self._gain_sqrt_value, torch.Tensor):
            return torch.linalg.eigvalsh(P)[:, 0]
        return lam[:, 0] / self._gain_sqrt_value**2

    @torch.no_grad()
    def restart(self, runs: torch.Tensor | None = None) -> None:
        """Zero ``P`` and ``Q`` of the runs in the boolean mask ``runs`` ``(B,)`` (all if None).

        The estimate is kept; the filters (5)/(34) start afresh from the next
        sample, as ``P(0) = Q(0) = 0`` at the start of learning.
        """
        state = self._state()
        if "P" not in state:
            return
        if runs is None:
            state["P"].zero_()
            state["Q"].zero_()
            state["lambda_min"].zero_()
            return
        keep = (~runs).to(state["P"].dtype)
        state["P"].mul_(keep[:, None, None])
        state["Q"].mul_(keep[:, None, None])
        state["lambda_min"].mul_(keep)

    def excitation(self) -> torch.Tensor:
        """``lambda_min(P)`` per run, shape ``(B,)`` (Remark 3, Lemma 3); 0 before any step."""
        state = self._state()
        if "lambda_min" not in state:
            return self.estimate.new_zeros(self.estimate.shape[0])
        return state["lambda_min"]

    def estimation_error(self) -> torch.Tensor:
        """``M = P theta_hat - Q`` (eqs. (6), (36)), same shape as the estimate."""
        state = self._state()
        theta = self.estimate
        if "P" not in state:
            return torch.zeros_like(theta)
        t = theta.unsqueeze(-1) if theta.ndim == 2 else theta
        M = state["P"] @ t - state["Q"]
        return M.squeeze(-1) if theta.ndim == 2 else M

    def error_bound(self) -> torch.Tensor:
        """``||M||_F / lambda_min(P)`` per run, shape ``(B,)``; ``inf`` before excitation.

        With ``M = -P (theta - theta_hat)`` (eq. (12)) this bounds
        ``||theta - theta_hat||_F`` from measured quantities alone when the
        approximation error is zero: the online convergence check of Remark 3.
        """
        M = self.estimation_error().flatten(1).norm(dim=1)
        lam = self.excitation()
        return torch.where(lam > 0, M / lam.clamp(min=torch.finfo(lam.dtype).tiny),
                           torch.full_like(lam, math.inf))

    def load_state_dict(self, state_dict):
        super().load_state_dict(state_dict)
        # the gain lives in param_groups; refresh its factor from what was loaded
        group = self.param_groups[0]
        self._gain_sqrt_value = self._gain_sqrt(group["gain"], self.estimate.shape[1], self.estimate)


def _as(bound, like):
    return None if bound is None else torch.as_tensor(bound, dtype=like.dtype, device=like.device)


def _shape(t):
    return tuple(t.shape) if isinstance(t, torch.Tensor) else type(t).__name__
