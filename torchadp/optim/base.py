"""The extension point for adaptive laws: :class:`AdaptiveLaw`."""

from __future__ import annotations

import math

import torch
from torch.optim import Optimizer


def regression_sample(phi, y):
    """``[phi; y]`` of one sample, shape ``(B, p + q)``: what a law keeps of a sample."""
    return torch.cat([phi, y], dim=-1)


def _unwrapped(name: str):
    """The function behind :class:`torch.optim.Optimizer`'s method ``name``."""
    method = getattr(Optimizer, name)
    return getattr(method, "__wrapped__", method)


class AdaptiveLaw(Optimizer):
    """A non-gradient optimizer that moves one estimate from samples, online.

    The contract (what the online loop and the tests rely on):

    * ``params`` is exactly one tensor, the estimate ``theta_hat``: ``(B, p, n)``
      or ``(B, p)`` (a vector per run). Every run ``b`` learns independently.
    * A sample is ``(phi (B, p), y (B, q))`` (``(B,)`` for a vector estimate with
      ``q = 1``); ``q`` is :meth:`target_width` (``n`` for a regression
      ``y = theta^T phi``). :meth:`identifier_sample` says what the law takes
      from an :class:`~torchadp.Identifier` (its filtered regression (11) by
      default).
    * The law's per-run state is the tensors named in :attr:`STATE`, kept in
      ``self.state[estimate]``; ``'sample'`` (the previous sample,
      :func:`regression_sample`) is always one of them.
    * :meth:`interval_function` gives the law over one sample interval as a
      pure function ``f(state, sample, theta, update) -> (state, theta)``; the
      eager :meth:`step`, the online loop and its compiled chunk all call it,
      so it uses no in-place writes, no ``.item()`` and no Python branch on a
      tensor's value (with ``unrolled=True``, no ``torch.linalg`` call either).
      ``update`` (a bool or a ``(B,)`` mask) says which runs' estimates move;
      the state moves in every run.
    * :meth:`initial_state` is the state at the first sample; :meth:`restart_state`
      (pure) starts the memory of the runs in a mask afresh, keeping the estimate.

    A subclass implements ``STATE``, :meth:`initial_state` and
    :meth:`_interval` (and, where it has one, :meth:`excitation_matrix`);
    :meth:`step`, :meth:`restart`, :meth:`reset` and the checks come from here.
    """

    #: the per-run tensors of the law's state
    STATE: tuple = ("sample",)

    def __init__(self, params, defaults: dict):
        params = list(params)
        if len(params) != 1 or not isinstance(params[0], torch.Tensor):
            raise ValueError(
                f"params must hold exactly one tensor (the estimate), got {len(params)} items")
        theta = params[0]
        if theta.ndim not in (2, 3):
            raise ValueError(
                f"the estimate must have shape (B, p, n) or (B, p), got {tuple(theta.shape)}")
        super().__init__(params, defaults)

    # torch wraps these so that dynamo never traces them, and the wrapper imports dynamo at
    # its first call (0.8 s of a process that needs none); no law is traced as an optimizer
    # (the compiled chunk calls the pure functions), so the laws call the wrapped functions
    add_param_group = _unwrapped("add_param_group")
    state_dict = _unwrapped("state_dict")
    load_state_dict = _unwrapped("load_state_dict")

    @property
    def estimate(self) -> torch.Tensor:
        """The estimated parameter ``theta_hat`` (the optimizer's one tensor)."""
        return self.param_groups[0]["params"][0]

    # -- what a subclass supplies ------------------------------------------------
    def target_width(self) -> int:
        """``q``, the width of a sample's target ``y``: the estimate's ``n`` by default."""
        theta = self.estimate
        return 1 if theta.ndim == 2 else theta.shape[2]

    def identifier_sample(self, identifier, filters, u_held):
        """The sample ``(phi, y)`` this law takes from ``identifier`` at the filters ``filters``.

        The filtered regression (11) by default; ``u_held`` is the control held
        over the interval that ends at this sample.
        """
        return identifier.regression(filters)

    def initial_state(self, sample: torch.Tensor) -> dict:
        """The state at the first sample (``sample``: :func:`regression_sample`)."""
        return {"sample": sample}

    def _interval(self, dt: float, unrolled: bool):
        """``f(state, sample, theta, update) -> (state, theta)``: see :meth:`interval_function`."""
        raise NotImplementedError

    def restart_state(self, state: dict, runs: torch.Tensor) -> dict:
        """``state`` with the memory of the runs in the mask ``runs (B,)`` started afresh (pure).

        A law without memory beyond the last sample returns it as it is.
        """
        return state

    def excitation_matrix(self, state: dict):
        """The matrix whose ``lambda_min`` measures this law's excitation, ``(B, p, p)``; None if none."""
        return None

    # -- built on the above --------------------------------------------------------
    def interval_function(self, dt: float, unrolled: bool = False):
        """The law over one sample interval of length ``dt`` as a pure function.

        Returns ``f(state, sample, theta, update=True) -> (state, theta)``:
        ``state`` (a dict of the :attr:`STATE` tensors, holding the previous
        sample) goes to the new ``sample`` (:func:`regression_sample`), and
        ``theta`` (the estimate's shape) moves where ``update`` (a bool or a
        ``(B,)`` mask) says. The law's settings are read now.
        ``unrolled=True``: small products and solves written out elementwise,
        for a compiled loop.
        """
        return self._interval(float(dt), unrolled)

    def prediction_function(self, dt: float, unrolled: bool = False):
        """``g(state, sample, theta, update=True) -> theta``: the estimate alone one interval on.

        The online loop's predictor: the critic's sample at the new time is
        taken with the weights there, predicted by ``g``, before the step
        proper (:class:`~torchadp.runtime.step.OnlineStep`). By default the estimate of
        :meth:`interval_function`; a law may predict more cheaply, leaving out
        state the prediction does not need.
        """
        f = self.interval_function(dt, unrolled)
        return lambda state, sample, theta, update=True: f(state, sample, theta, update)[1]

    def predictor_corrector(self, dt: float, unrolled: bool = False):
        """``(predict, correct)``: the online loop's predictor and its step proper.

        ``predict(state, sample, theta, update=True, **extra) -> (theta,
        prediction)`` and ``correct(state, sample, theta, update=True,
        prediction=None, **extra) -> (state, theta)``, the corrector given
        what the predictor left on the same interval, which a law may reuse.
        By default :meth:`prediction_function`, leaving None, and
        :meth:`interval_function`.
        """
        predict, f = self.prediction_function(dt, unrolled), self.interval_function(dt, unrolled)

        def correct(state, sample, theta, update=True, prediction=None, **extra):
            return f(state, sample, theta, update, **extra)
        return (lambda state, sample, theta, update=True, **extra:
                (predict(state, sample, theta, update, **extra), None)), correct

    def _state(self):
        return self.state[self.estimate]

    def _checked_sample(self, phi, y):
        """Check a sample and return ``phi (B, p)``, ``y (B, q)``."""
        theta = self.estimate
        B, p = theta.shape[:2]
        q = self.target_width()
        y_shape = (B,) if theta.ndim == 2 and q == 1 else (B, q)
        if not isinstance(phi, torch.Tensor) or phi.shape != (B, p):
            raise ValueError(f"phi must have shape ({B}, {p}), got {_shape(phi)}")
        if not isinstance(y, torch.Tensor) or y.shape != y_shape:
            raise ValueError(f"y must have shape {y_shape}, got {_shape(y)}")
        return phi, (y.unsqueeze(-1) if len(y_shape) == 1 else y)

    @torch.no_grad()
    def step(self, phi: torch.Tensor, y: torch.Tensor, dt: float, update=True):
        """Advance the law by one sample interval of length ``dt``.

        The first call only records the sample (:meth:`initial_state`). Each
        later call moves the state from the previous sample to this one and
        (if ``update``) the estimate over the same interval; ``update=False``,
        or a boolean tensor ``(B,)`` run by run, holds the estimate.

        Parameters
        ----------
        phi : Tensor (B, p)
            Regressor at the new sample time.
        y : Tensor (B, q) or (B,)
            Target at the new sample time.
        dt : float
            Time since the previous sample (> 0).
        update : bool or Tensor (B,) of bool, default True
        """
        phi, y = self._checked_sample(phi, y)
        state = self._state()
        sample = regression_sample(phi, y)
        _forget_eigenvalues(state)
        if "sample" not in state:
            state.update(self.initial_state(sample))
            return
        if isinstance(dt, bool) or not (isinstance(dt, (int, float)) and math.isfinite(dt)
                                        and dt > 0):
            raise ValueError(f"dt must be finite and > 0, got {dt!r}")
        if isinstance(update, torch.Tensor) and update.shape != (phi.shape[0],):
            raise ValueError(f"update must be a bool or a ({phi.shape[0]},) tensor, "
                             f"got shape {tuple(update.shape)}")
        new_state, new = self.interval_function(dt)(
            {k: state[k] for k in self.STATE}, sample, self.estimate, update)
        state.update(new_state)
        self.estimate.copy_(new)

    @property
    def stepped(self) -> bool:
        """Whether the law holds state from earlier samples (see :meth:`reset`)."""
        return "sample" in self._state()

    @torch.no_grad()
    def restart(self, runs: torch.Tensor | None = None) -> None:
        """Start the memory of the runs in the boolean mask ``runs (B,)`` afresh (all if None).

        The estimate is kept (see :meth:`restart_state`).
        """
        state = self._state()
        if "sample" not in state:
            return
        if runs is None:
            runs = torch.ones(self.estimate.shape[0], dtype=torch.bool,
                              device=self.estimate.device)
        state.update(self.restart_state({k: state[k] for k in self.STATE}, runs))
        _forget_eigenvalues(state)

    @torch.no_grad()
    def reset(self) -> None:
        """Forget every sample: the next :meth:`step` starts afresh.

        The estimate itself is not touched (reset the module that owns it, e.g.
        :meth:`torchadp.TrackingController.reset`).
        """
        self._state().clear()

    def eigenvalue_range(self):
        """``(lambda_min, lambda_max)`` of :meth:`excitation_matrix` per run, each ``(B,)``.

        Zeros before any step; None for a law without an excitation matrix.
        Computed when asked and kept until the next step.
        """
        state = self._state()
        if "lambda_min" not in state:
            if "sample" not in state:
                zero = self.estimate.new_zeros(self.estimate.shape[0])
                return (zero, zero) if self._has_excitation() else None
            P = self.excitation_matrix({k: state[k] for k in self.STATE})
            if P is None:
                return None
            state["lambda_min"], state["lambda_max"] = eigenvalue_range(P)
        return state["lambda_min"], state["lambda_max"]

    def _has_excitation(self) -> bool:
        return type(self).excitation_matrix is not AdaptiveLaw.excitation_matrix

    def excitation(self):
        """``lambda_min`` of :meth:`excitation_matrix` per run, ``(B,)``; None without one."""
        r = self.eigenvalue_range()
        return None if r is None else r[0]


#: a 3 x 3 matrix takes ``eigvalsh`` where the cubic's ``|r|`` (below) is above
#: this: two eigenvalues close against the spread, where the closed form loses
#: accuracy (``d phi / d r`` grows as ``1 / sqrt(1 - r^2)``: an error in ``r``
#: of a few ``1e-16`` moves the roots by up to about ``1e-13`` of the spread
#: here). In the paper's example 0.1% of the excitation matrices lie above it.
_CUBIC_R_MAX = 1 - 1e-6
#: fewer matrices than this take ``eigvalsh`` (measured: 100 of them 67 us, the
#: closed form 168 us; 1000: 601 against 262 us)
_CLOSED_FORM_BATCH = 512
#: below this ``lambda_min / lambda_max`` too: the closed forms find ``lambda_min``
#: to about ``1e-13 lambda_max``, so to 1e-7 of itself above it
_CLOSED_FORM_RATIO_MIN = 1e-6


def eigenvalue_range(P):
    """``(lambda_min, lambda_max)`` of each symmetric PSD ``P (..., p, p)``, clamped at 0.

    For ``p <= 3`` and at least :data:`_CLOSED_FORM_BATCH` matrices by
    :func:`closed_form_range`, with ``eigvalsh`` for the matrices it leaves
    out; otherwise by ``eigvalsh``. (``eigvalsh`` of a batch of 3 x 3 matrices
    costs about 0.55 us each, the closed form's ~40 batched operations 0.09 us
    each from 10,000 matrices on, but more than ``eigvalsh`` below a few
    hundred.)
    """
    if P.shape[-1] > 3 or P[..., 0, 0].numel() < _CLOSED_FORM_BATCH:
        ev = torch.linalg.eigvalsh(P).clamp(min=0)
        return ev[..., 0], ev[..., -1]
    low, high, exact = closed_form_range(P)
    missing = ~exact
    if bool(missing.any()):
        ev = torch.linalg.eigvalsh(P[missing])
        low, high = low.index_put((missing,), ev[..., 0]), high.index_put((missing,), ev[..., -1])
    return low.clamp(min=0), high.clamp(min=0)


def closed_form_range(P):
    """``(lambda_min, lambda_max, exact)`` of symmetric ``P (..., p, p)``, ``p <= 3``, in closed form.

    ``p = 2`` by the quadratic; ``p = 3`` by the trigonometric roots of the
    characteristic cubic, ``q + 2 s cos(phi + 2 pi k / 3)`` with ``q = tr P / 3``,
    ``s^2 = |P - q I|_F^2 / 6`` and ``cos 3 phi = r = det((P - q I) / s) / 2``.
    ``exact`` (bool) is False where the cubic's roots are ill-conditioned
    (``|r| >`` :data:`_CUBIC_R_MAX`) or ``lambda_min`` is below
    :data:`_CLOSED_FORM_RATIO_MIN` of ``lambda_max``; elsewhere both are within
    about ``1e-13`` of ``lambda_max`` and ``lambda_min`` within 1e-7 of itself
    (``eigvalsh``: about ``1e-16`` of ``lambda_max``).
    """
    p = P.shape[-1]
    if p == 1:
        return P[..., 0, 0], P[..., 0, 0], torch.ones_like(P[..., 0, 0], dtype=torch.bool)
    if p == 2:
        mean = 0.5 * (P[..., 0, 0] + P[..., 1, 1])
        radius = torch.hypot(0.5 * (P[..., 0, 0] - P[..., 1, 1]), P[..., 0, 1])
        low, high = mean - radius, mean + radius
        return low, high, ~(radius > 0) | (low >= _CLOSED_FORM_RATIO_MIN * high)
    if p != 3:
        raise ValueError(f"closed_form_range needs p <= 3, got P of shape {tuple(P.shape)}")
    # the six entries of a symmetric P, and few operations on them: each is a pass over all
    # the matrices (at 100 x 1024 of them, 5.6 against 7.7 ms written as the general 3 x 3)
    a00, a11, a22, a01, a02, a12 = (P[..., i, j] for i, j in
                                    ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2)))
    q = (a00 + a11 + a22) / 3
    d0, d1, d2 = a00 - q, a11 - q, a22 - q
    o01, o02, o12 = a01 * a01, a02 * a02, a12 * a12
    s2 = (d0 * d0 + d1 * d1 + d2 * d2 + 2 * (o01 + o02 + o12)) / 6
    s = torch.sqrt(s2)
    scattered = s > 0  # else P = q I
    det = d0 * (d1 * d2 - o12) - d1 * o02 - d2 * o01 + 2 * a01 * a02 * a12  # det(P - q I)
    r = det / (2 * torch.where(scattered, s2 * s, 1))
    phi = torch.acos(r.clamp(-1, 1)) / 3
    low = q + 2 * s * torch.cos(phi + 2 * math.pi / 3)
    high = q + 2 * s * torch.cos(phi)
    return low, high, ~scattered | ((r.abs() <= _CUBIC_R_MAX)
                                    & (low >= _CLOSED_FORM_RATIO_MIN * high))


#: keys of a law's state that cache eigenvalues (not part of the online state)
EIGENVALUE_KEYS = ("lambda_min", "lambda_max")


def _forget_eigenvalues(state):
    for key in EIGENVALUE_KEYS:
        state.pop(key, None)


def matrix(theta):
    """An estimate as a matrix: ``(B, p)`` becomes ``(B, p, 1)``, ``(B, p, n)`` stays."""
    return theta.unsqueeze(-1) if theta.ndim == 2 else theta


def where_update(update, new, theta):
    """``new`` where ``update`` (a bool or a ``(B,)`` mask) holds, else ``theta``."""
    if isinstance(update, torch.Tensor):
        return torch.where(update.view(-1, *([1] * (theta.ndim - 1))), new, theta)
    return new if update else theta


def positive_gain(name, gain, like):
    """A positive scalar as a float, or per-run positive gains ``(B,)`` as a ``(B, 1, 1)`` tensor.

    A 1-D tensor or list of length ``B`` (the estimate's batch) gives each run
    its own gain, so one batched loop sweeps gains.
    """
    if isinstance(gain, (int, float)) and not isinstance(gain, bool):
        if not (math.isfinite(gain) and gain > 0):
            raise ValueError(f"{name} must be finite and > 0, got {gain!r}")
        return float(gain)
    g = torch.as_tensor(gain, dtype=like.dtype, device=like.device)
    B = like.shape[0]
    if g.shape != (B,) or not (torch.isfinite(g).all() and (g > 0).all()):
        raise ValueError(f"{name} must be a positive number or {B} positive numbers (one per "
                         f"run), got {_describe(gain)}")
    return g.view(B, 1, 1)


def _describe(value):
    if isinstance(value, torch.Tensor):
        return f"a tensor of shape {tuple(value.shape)}"
    return repr(value)


def _shape(t):
    return tuple(t.shape) if isinstance(t, torch.Tensor) else type(t).__name__
