"""The parameter-estimation-error law against exact truths."""

import io
import math

import numpy as np
import pytest
import scipy.integrate
import scipy.linalg
import torch

from torchadp.optim.discretize import foh_coefficients
from torchadp.optim import ParameterEstimationError, RecursiveLeastSquares, law_step
from torchadp.optim.pee import least_squares_step

THETA = torch.tensor([[[2.0, -1.0], [0.5, 3.0], [-1.5, 0.25]]], dtype=torch.float64)  # (1, 3, 2)


def regressor(t):
    return torch.tensor([[math.sin(t), math.cos(2 * t), 1.0]])


def run_regression(gain=20.0, T=3.0, dt=1e-3, theta0=None, phi=regressor):
    theta_hat = torch.zeros_like(THETA) if theta0 is None else theta0.clone()
    law = ParameterEstimationError([theta_hat], gain=gain, ell=1.0)
    errors = []
    for i in range(round(T / dt) + 1):
        f = phi(i * dt)
        law.step(f, (f.unsqueeze(1) @ THETA).squeeze(1), dt)
        errors.append((THETA - theta_hat).norm().item())
    return law, theta_hat, torch.tensor(errors)


@pytest.mark.parametrize("rate,dt", [(1000.0, 1e-3), (1.0, 1e-3), (1.0, 1e-6), (3.0, 0.4)])
def test_foh_coefficients_are_the_exact_integrals(rate, dt):
    decay, c0, c1 = foh_coefficients(rate, dt)
    q = dict(epsabs=0, epsrel=1e-13)
    e1 = scipy.integrate.quad(lambda s: math.exp(-rate * (dt - s)) * s / dt, 0, dt, **q)[0]
    e0 = scipy.integrate.quad(lambda s: math.exp(-rate * (dt - s)) * (1 - s / dt), 0, dt, **q)[0]
    assert decay == pytest.approx(math.exp(-rate * dt), rel=1e-15)
    assert c0 == pytest.approx(e0, rel=1e-11)
    assert c1 == pytest.approx(e1, rel=1e-11)


def test_filtered_matrices_converge_at_second_order():
    """P, Q against an accurate ODE solution of (5); halving dt quarters the error."""
    T = 2.0
    phi = lambda t: torch.tensor([[math.sin(3 * t), math.cos(t)]])
    y = lambda t: torch.tensor([[t * t]])

    def rhs(t, z):
        f, v = phi(t)[0].numpy(), y(t)[0].numpy()
        P, Q = z[:4].reshape(2, 2), z[4:].reshape(2, 1)
        return list((-P + f[:, None] * f[None, :]).ravel()) + list((-Q + f[:, None] * v).ravel())

    exact = scipy.integrate.solve_ivp(rhs, (0, T), [0.0] * 6, rtol=1e-12, atol=1e-12).y[:, -1]
    errors = []
    for dt in (0.02, 0.01):
        law = ParameterEstimationError([torch.zeros(1, 2, 1)], gain=1.0)
        for i in range(round(T / dt) + 1):
            law.step(phi(i * dt), y(i * dt), dt, update=False)
        P, Q = law.filtered_matrices()
        got = torch.cat([P.flatten(), Q.flatten()])
        errors.append((got - torch.tensor(exact)).abs().max().item())
    assert errors[1] < 1e-4
    assert errors[0] / errors[1] == pytest.approx(4.0, rel=0.05)


def test_estimation_error_is_minus_P_times_weight_error():
    """Eqs. (12)/(37): M = P theta_hat - Q = -P (theta - theta_hat) when y = theta^T phi."""
    law, theta_hat, _ = run_regression(T=0.7)
    P, _ = law.filtered_matrices()
    torch.testing.assert_close(law.estimation_error(), -P @ (THETA - theta_hat),
                               rtol=1e-10, atol=1e-12)


def test_error_decays_exponentially_under_excitation():
    """Lyapunov bound (14): ||theta_tilde(t)|| <= ||theta_tilde(t0)|| exp(-g int lambda_min(P))."""
    gain, dt = 100.0, 1e-3
    theta_hat = torch.zeros_like(THETA)
    law = ParameterEstimationError([theta_hat], gain=gain)
    integral, start, checked = 0.0, None, 0
    for i in range(3001):
        t = i * dt
        f = torch.tensor([[math.sin(5 * t), math.cos(7 * t), 1.0]])
        law.step(f, (f.unsqueeze(1) @ THETA).squeeze(1), dt)
        err = (THETA - theta_hat).norm().item()
        if i * dt >= 0.5:
            if start is None:
                start = err
            else:
                integral += gain * law.excitation().item() * dt
                assert err <= start * math.exp(-integral) * 1.01 + 1e-12
                checked += 1
    assert checked > 2000 and integral > 5  # the bound was a real constraint
    assert (THETA - theta_hat).norm() < 1e-6 * start


def test_estimate_stays_put_without_excitation():
    # no regressor at all: nothing moves
    theta0 = torch.full_like(THETA, 0.3)
    _, theta_hat, _ = run_regression(theta0=theta0, phi=lambda t: torch.zeros(1, 3))
    torch.testing.assert_close(theta_hat, theta0, rtol=0, atol=0)
    # one unexcited direction: its row keeps its initial value (to round-off)
    _, theta_hat, _ = run_regression(
        theta0=theta0, phi=lambda t: torch.tensor([[math.sin(t), 0.0, math.cos(3 * t)]]))
    torch.testing.assert_close(theta_hat[0, 1], theta0[0, 1], rtol=0, atol=1e-12)
    torch.testing.assert_close(theta_hat[0, [0, 2]], THETA[0, [0, 2]], rtol=0, atol=1e-4)


def _frozen_problem(gain):
    g = torch.Generator().manual_seed(0)
    X = torch.randn(3, 3, generator=g)
    P = (X @ X.T + 0.1 * torch.eye(3)).unsqueeze(0)
    Q = torch.randn(1, 3, 2, generator=g)
    theta0 = torch.randn(1, 3, 2, generator=g)
    G = gain * torch.eye(3) if isinstance(gain, float) else torch.tensor(gain)
    factor = gain if isinstance(gain, float) else torch.linalg.cholesky(G)
    return P, Q, theta0, G, factor


def _exact(P, Q, theta0, G, h):
    """theta' = -G P theta + G Q with P, Q frozen, via the augmented matrix exponential."""
    Aug = torch.zeros(5, 5)
    Aug[:3, :3], Aug[:3, 3:] = -G @ P[0], G @ Q[0]
    E = torch.tensor(scipy.linalg.expm(h * Aug.numpy()))
    return E[:3, :3] @ theta0[0] + E[:3, 3:]


@pytest.mark.parametrize("gain", [7.0, [[3.0, 1.0, 0.0], [1.0, 2.0, 0.5], [0.0, 0.5, 1.0]]])
def test_law_step_is_third_order_against_the_matrix_exponential(gain):
    P, Q, theta0, G, factor = _frozen_problem(gain)
    errors = [(law_step(theta0, P, Q, factor, h)[0] - _exact(P, Q, theta0, G, h)).abs().max()
              for h in (2e-3, 1e-3)]
    assert errors[1] < 1e-6
    assert errors[0] / errors[1] == pytest.approx(16.0, rel=0.1)  # local error O(h^4)


@pytest.mark.parametrize("gain", [7.0, [[3.0, 1.0, 0.0], [1.0, 2.0, 0.5], [0.0, 0.5, 1.0]]])
def test_law_step_is_L_stable(gain):
    """A huge step lands on the least-squares estimate P^-1 Q (what exp(-h G P) -> 0 gives)."""
    P, Q, theta0, G, factor = _frozen_problem(gain)
    got = law_step(theta0, P, Q, factor, 1e6)
    torch.testing.assert_close(got, torch.linalg.solve(P, Q), rtol=1e-5, atol=1e-8)


def test_law_step_without_excitation_moves_by_h_gamma_Q():
    theta0, Q = torch.randn(1, 3, 2), torch.randn(1, 3, 2)
    got = law_step(theta0, torch.zeros(1, 3, 3), Q, 4.0, 0.1)
    torch.testing.assert_close(got, theta0 + 0.1 * 4.0 * Q, rtol=0, atol=1e-15)


def test_stable_at_1khz_where_explicit_euler_is_not():
    """Gamma lambda_max(P) dt = 30 (the paper's example has about 30 at 1 kHz)."""
    gain, dt = 350.0, 1e-3
    phi = lambda t: 10 * torch.tensor([[math.sin(t), math.cos(2 * t), 1.0]])
    law, theta_hat, errors = run_regression(gain=gain, dt=dt, phi=phi)
    P, _ = law.filtered_matrices()
    assert gain * torch.linalg.eigvalsh(P).max() * dt > 20
    assert errors[-1] < 1e-8 and torch.isfinite(errors).all()
    # explicit Euler on the same P would multiply the stiff mode by |1 - 30| per step
    assert abs(1 - gain * torch.linalg.eigvalsh(P).max().item() * dt) > 2


def test_vector_estimate_and_projection():
    w = torch.zeros(2, 3)  # (B, l): the critic's shape
    law = ParameterEstimationError([w], gain=50.0, lower=-0.5, upper=[1.0, 1.0, 0.2])
    truth = torch.tensor([2.0, -1.0, 0.5])
    for i in range(3001):
        t = i * 1e-3
        f = torch.tensor([[math.sin(t), math.cos(3 * t), 1.0]] * 2)
        law.step(f, f @ truth, 1e-3)
    torch.testing.assert_close(w, torch.tensor([[1.0, -0.5, 0.2]] * 2))


def test_update_mask_holds_runs_and_restart_zeroes():
    w = torch.zeros(2, 2)
    law = ParameterEstimationError([w], gain=10.0)
    f = torch.tensor([[1.0, 0.5], [1.0, 0.5]])
    law.step(f, f.sum(-1), 1e-2)
    for _ in range(10):
        law.step(f, f.sum(-1), 1e-2, update=torch.tensor([True, False]))
    assert w[0].abs().sum() > 0 and w[1].abs().sum() == 0
    law.restart(torch.tensor([False, True]))
    P, Q = law.filtered_matrices()
    assert P[1].abs().sum() == 0 and Q[1].abs().sum() == 0 and P[0].abs().sum() > 0


def test_state_dict_round_trip_continues_identically():
    law, theta_hat, _ = run_regression(T=0.5)
    buf = io.BytesIO()
    torch.save({"theta": theta_hat, "law": law.state_dict()}, buf)
    buf.seek(0)
    saved = torch.load(buf)
    theta2 = saved["theta"].clone()
    law2 = ParameterEstimationError([theta2], gain=1.0)  # the gain comes back from the file
    law2.load_state_dict(saved["law"])
    for i in range(501, 600):
        f = regressor(i * 1e-3)
        for lw in (law, law2):
            lw.step(f, (f.unsqueeze(1) @ THETA).squeeze(1), 1e-3)
    assert torch.equal(theta_hat, theta2)
    assert law2.param_groups[0]["gain"] == 20.0


def test_error_bound_bounds_the_error():
    law, theta_hat, _ = run_regression(T=1.0)
    bound = law.error_bound()
    assert (THETA - theta_hat).norm() <= bound.item() * (1 + 1e-9)
    fresh = ParameterEstimationError([torch.zeros(1, 3, 2)], gain=1.0)
    assert math.isinf(fresh.error_bound().item())


BAD = [
    (dict(gain=0.0), "gain"),
    (dict(gain=-1.0), "gain"),
    (dict(gain=float("inf")), "gain"),
    (dict(gain=[[1.0, 2.0], [2.0, 1.0]]), "gain"),  # wrong size for p = 3
    (dict(gain=[[1.0, 0, 0], [0, -1.0, 0], [0, 0, 1.0]]), "positive definite"),
    (dict(gain=[[1.0, 1.0, 0], [0, 1.0, 0], [0, 0, 1.0]]), "symmetric"),
    (dict(gain=1.0, ell=0.0), "ell"),
    (dict(gain=1.0, ell=float("nan")), "ell"),
]


@pytest.mark.parametrize("kwargs,word", BAD, ids=[str(k) for k, _ in BAD])
def test_bad_settings_raise(kwargs, word):
    with pytest.raises(ValueError, match=word):
        ParameterEstimationError([torch.zeros(1, 3, 2)], **kwargs)


def test_bad_samples_raise():
    with pytest.raises(ValueError, match="exactly one tensor"):
        ParameterEstimationError([torch.zeros(1, 3, 2), torch.zeros(1, 3)], gain=1.0)
    with pytest.raises(ValueError, match="shape"):
        ParameterEstimationError([torch.zeros(3)], gain=1.0)
    law = ParameterEstimationError([torch.zeros(1, 3, 2)], gain=1.0)
    with pytest.raises(ValueError, match="phi must have shape \\(1, 3\\)"):
        law.step(torch.zeros(1, 2), torch.zeros(1, 2), 1e-3)
    with pytest.raises(ValueError, match="y must have shape \\(1, 2\\)"):
        law.step(torch.zeros(1, 3), torch.zeros(1, 3), 1e-3)
    law.step(torch.zeros(1, 3), torch.zeros(1, 2), 1e-3)
    with pytest.raises(ValueError, match="dt"):
        law.step(torch.zeros(1, 3), torch.zeros(1, 2), 0.0)


def test_error_bound_below_agrees_with_the_error_bound():
    """The Cholesky test of ||M|| / lambda_min(P) < tol against the eigenvalue definition."""
    law, _, _ = run_regression(T=0.3)
    bound = law.error_bound().item()
    for factor in (0.5, 0.99, 1.01, 2.0):
        assert bool(law.error_bound_below(bound * factor)) == (factor > 1)


@pytest.mark.parametrize("p", [1, 3, 6])
def test_unrolled_solve_and_definiteness_agree_with_linalg(p):
    from torchadp.compile.small import solve_unrolled
    from torchadp.optim.pee import positive_definite_unrolled

    g = torch.Generator().manual_seed(p)
    M = torch.randn(6, p, p, generator=g)
    D = M @ M.mT + 0.1 * torch.eye(p)
    r = torch.randn(6, p, 2, generator=g)
    torch.testing.assert_close(solve_unrolled(D, r), torch.linalg.solve(D, r), rtol=1e-10,
                               atol=1e-12)
    # one matrix for all runs (g(x) at a reference shared by the runs), or one right side
    for shared_D, shared_r in ((D[:1], r), (D, r[:1])):
        torch.testing.assert_close(solve_unrolled(shared_D, shared_r),
                                   torch.linalg.solve(shared_D, shared_r), rtol=1e-10, atol=1e-12)
    S = M + M.mT  # symmetric, mostly indefinite
    S[:3] = D[:3]
    expected = torch.linalg.cholesky_ex(S)[1] == 0
    assert expected[:3].all() and not expected.all()
    assert torch.equal(positive_definite_unrolled(S), expected)


def test_unrolled_factor_of_a_semi_definite_matrix():
    """L L^T = X for positive definite X, and for X singular along a coordinate (a zero
    weight of the recursive step), where torch.linalg.cholesky fails."""
    from torchadp.compile.small import psd_factor_unrolled

    g = torch.Generator().manual_seed(0)
    M = torch.randn(4, 3, 3, generator=g, dtype=torch.float64)
    X = M @ M.mT
    X[2:, 2, :] = X[2:, :, 2] = 0
    L = psd_factor_unrolled(X)
    torch.testing.assert_close(L @ L.mT, X, rtol=0, atol=1e-14)
    assert torch.equal(L, L.tril()) and bool((L[2:, 2, 2] == 0).all())
    torch.testing.assert_close(L[:2], torch.linalg.cholesky(X[:2]), rtol=0, atol=1e-14)
    assert bool((torch.linalg.cholesky_ex(X[2:]).info != 0).all())


@pytest.mark.parametrize("columns", [1, 2, 9])
def test_symmetric_product_is_the_matrix_product(columns):
    """``(X^T P)^T`` column by column up to ``THIN_COLUMNS``, one product above: ``P X`` for a
    symmetric ``P``, and on a view of the packed ``[P | Q]`` as the law passes it."""
    from torchadp.compile.small import THIN_COLUMNS, symmetric_product

    assert 2 <= THIN_COLUMNS < 9
    g = torch.Generator().manual_seed(columns)
    M = torch.randn(2, 30, 31, generator=g)
    PQ = torch.cat([M[..., :30] + M[..., :30].mT, M[..., 30:]], -1)
    X = torch.randn(2, 30, columns, generator=g)
    got = symmetric_product(PQ[..., :30], X)
    assert got.shape == (2, 30, columns)
    torch.testing.assert_close(got, PQ[..., :30] @ X, rtol=1e-13, atol=1e-13)


@pytest.mark.parametrize("gain", [50.0, [[2.0, 0.5], [0.5, 1.0]]])
def test_unrolled_law_step_agrees_with_the_library_solve(gain):
    g = torch.Generator().manual_seed(0)
    phi = torch.randn(4, 2, 30, generator=g)
    P = phi @ phi.mT
    Q = torch.randn(4, 2, 3, generator=g)
    theta = torch.randn(4, 2, 3, generator=g)
    L = ParameterEstimationError._checked_gain(gain, theta)
    torch.testing.assert_close(law_step(theta, P, Q, L, 1e-3, unrolled=True),
                               law_step(theta, P, Q, L, 1e-3), rtol=1e-12, atol=1e-12)


def _large_problem(p=40, q=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    phi = torch.randn(3, p, 3 * p, generator=g)
    return (phi @ phi.mT / p, torch.randn(3, p, q, generator=g),
            torch.randn(3, p, q, generator=g))


@pytest.mark.parametrize("gain", [1000.0, "matrix"])
def test_krylov_law_step_agrees_with_the_dense_one(gain):
    """A full Krylov space is the dense step; half of it is already within 1e-9 at p = 40."""
    P, Q, theta = _large_problem()
    if gain == "matrix":
        gain = torch.linalg.cholesky(30.0 * torch.eye(40) + 3.0)
    dense = law_step(theta, P, Q, gain, 1e-3)
    torch.testing.assert_close(law_step(theta, P, Q, gain, 1e-3, krylov_dim=39), dense,
                               rtol=1e-10, atol=1e-10)
    assert (law_step(theta, P, Q, gain, 1e-3, krylov_dim=20) - dense).abs().max() < 1e-9
    assert (dense - theta).abs().max() > 0.1  # the step is not trivially small


def test_krylov_law_step_is_stable_for_stiff_gains():
    """Gamma lambda_max dt up to 1e8 with a space of 8: the estimate heads for P^-1 Q, bounded."""
    P, _, _ = _large_problem(q=1)
    truth = torch.ones(3, 40, 1)
    theta = torch.zeros(3, 40, 1)
    for gain in (1e3, 1e6, 1e9):
        new = law_step(theta, P, P @ truth, gain, 1e-3, krylov_dim=8)
        assert (new - truth).norm() < (theta - truth).norm()


@pytest.mark.parametrize("krylov_dim", [2, 10])
def test_krylov_law_step_leaves_the_least_squares_estimate_where_it_is(krylov_dim):
    """The step acts on the residual b - S z: at P theta = Q it is zero at any Krylov size,
    so a small space changes the way to the estimate, never the estimate."""
    P, _, _ = _large_problem(q=1)
    truth = torch.randn(3, 40, 1, generator=torch.Generator().manual_seed(5))
    new = law_step(truth, P, P @ truth, 1000.0, 1e-3, krylov_dim=krylov_dim)
    torch.testing.assert_close(new, truth, rtol=0, atol=1e-12)


def _low_rank_change(P, Q, theta, seed):
    """The change the corrector's new sample makes, ``(P + E, Q + dQ, P_change, dQ,
    directions)``: ``E = w (a a^T - b b^T)``, ``dQ = w (a y_a^T - b y_b^T)``, the predictor's
    sample ``b`` moved by a hundredth to ``a``, at the weight of one sample in ``P``'s memory of
    about a thousand (as at ``dt = 1e-3``, ``ell = 1``)."""
    g = torch.Generator().manual_seed(seed)
    b = torch.randn(*theta.shape[:2], 1, generator=g)
    a = b + 0.01 * torch.randn(*theta.shape[:2], 1, generator=g)
    yb = torch.randn(theta.shape[0], 1, Q.shape[-1], generator=g)
    ya = yb + 0.01 * torch.randn(theta.shape[0], 1, Q.shape[-1], generator=g)
    w = 1e-3 * torch.linalg.matrix_norm(P, 2)[:, None, None] / (b.mT @ b)
    a, b, ya, yb = a * w.sqrt(), b * w.sqrt(), ya * w.sqrt(), yb * w.sqrt()
    dQ = a @ ya - b @ yb

    def P_change(V):
        return a @ (a.mT @ V) - b @ (b.mT @ V)
    return P + P_change(torch.eye(P.shape[-1])), Q + dQ, P_change, dQ, torch.cat([a, b], -1)


@pytest.mark.parametrize("gain", [1000.0, "matrix"])
def test_a_corrector_from_the_predictors_space_is_the_dense_step_of_the_changed_law(gain):
    """``krylov_correction`` widened to the whole space is the dense step of ``P + E`` to
    rounding; from a predictor's space of 10 of 40 widened twice by the change, as close to it
    as a space of 10 of its own (2.4e-6 of the step's move here, both), with two products with
    ``P`` where that makes 11."""
    from torchadp.optim.pee import _krylov_law_correction, _krylov_law_step

    P, Q, theta = _large_problem()
    if gain == "matrix":
        gain = torch.linalg.cholesky(1000.0 * torch.eye(40) + 100.0)  # stiff, as the scalar
    P1, Q1, P_change, dQ, directions = _low_rank_change(P, Q, theta, seed=7)
    dense = law_step(theta, P1, Q1, gain, 1e-3)
    move = (dense - theta).norm()
    own = (law_step(theta, P1, Q1, gain, 1e-3, krylov_dim=10) - dense).norm()
    assert move > 0.1 and own > 1e-8 * move  # a space of 10 of 40 is not exact
    for dim, depth, tol in ((30, 5, 1e-10 * move), (10, 2, 1.2 * own)):
        _, memo = _krylov_law_step(theta, Q, gain, 1e-3, dim, lambda V: P @ V, memo=True)
        assert memo["basis"].shape == memo["images"].shape == (3 * 2, dim, 40)
        got = _krylov_law_correction(theta, gain, 1e-3, memo, lambda V: P1 @ V, P_change, dQ,
                                     directions, depth=depth)
        assert (got - dense).norm() < tol


def test_a_corrector_from_the_predictors_space_leaves_the_least_squares_estimate():
    """Where ``(P + E) theta = Q + dQ`` the corrected step is zero to rounding, as the law's:
    its residual, carried over from the predictor's, is."""
    from torchadp.optim.pee import _krylov_law_correction, _krylov_law_step

    P, _, _ = _large_problem(q=1)
    truth = torch.randn(3, 40, 1, generator=torch.Generator().manual_seed(5))
    _, _, P_change, _, directions = _low_rank_change(P, P @ truth, truth, seed=3)
    _, memo = _krylov_law_step(truth, P @ truth, 1000.0, 1e-3, 8, lambda V: P @ V, memo=True)
    got = _krylov_law_correction(truth, 1000.0, 1e-3, memo,
                                 lambda V: P @ V + P_change(V), P_change, P_change(truth),
                                 directions)
    torch.testing.assert_close(got, truth, rtol=0, atol=1e-12)


def test_krylov_dim_is_chosen_by_size_and_checked():
    from torchadp.optim.pee import KRYLOV_ABOVE, KRYLOV_DIM

    small, large = torch.zeros(1, KRYLOV_ABOVE), torch.zeros(1, KRYLOV_ABOVE + 1)
    assert ParameterEstimationError([small], gain=1.0).param_groups[0]["krylov_dim"] is None
    assert (ParameterEstimationError([large], gain=1.0).param_groups[0]["krylov_dim"]
            == KRYLOV_DIM)
    with pytest.raises(ValueError, match="krylov_dim"):
        ParameterEstimationError([large], gain=1.0, krylov_dim=0)


@pytest.mark.parametrize("krylov_dim", [None, 12])
def test_prediction_is_the_steps_estimate_without_the_filters(krylov_dim):
    """Dense: the interval function's estimate exactly; Krylov (a space of at most
    ``PREDICTOR_KRYLOV_DIM``, the filters not formed): its move within 1e-4 of the step's
    on a fully excited p = 40 (measured 2.6e-5)."""
    from torchadp.optim.pee import PREDICTOR_KRYLOV_DIM

    g = torch.Generator().manual_seed(3)
    W = torch.randn(3, 40, generator=g)
    law = ParameterEstimationError([W], gain=1000.0, krylov_dim=krylov_dim)
    P, _, _ = _large_problem(q=1)
    state = {"PQ": torch.cat([P, torch.randn(3, 40, 1, generator=g)], -1),
             "sample": torch.randn(3, 41, generator=g)}
    sample = torch.randn(3, 41, generator=g)
    stepped = law.interval_function(1e-3)(state, sample, W)[1]
    predicted = law.prediction_function(1e-3)(state, sample, W)
    if krylov_dim is None:
        assert torch.equal(predicted, stepped)
    else:
        assert PREDICTOR_KRYLOV_DIM < krylov_dim
        assert 0 < (predicted - stepped).norm() < 1e-4 * (stepped - W).norm()
    assert (stepped - W).abs().max() > 1e-3
    # a law without its own prediction predicts its step's estimate
    base = RecursiveLeastSquares([W.clone()], gain=10.0)
    rstate = base.initial_state(state["sample"])
    assert torch.equal(base.prediction_function(1e-3)(rstate, sample, W),
                       base.interval_function(1e-3)(rstate, sample, W)[1])


def _spectra(N, p, seed=0):
    """Symmetric PSD ``(N, p, p)`` with the spectra that trouble a closed form.

    Eigenvalues over 16 decades, with two of them close (relative gaps down to
    1e-12) at the bottom or at the top, beside zero, rank-one and scalar ``P``.
    """
    g = torch.Generator().manual_seed(seed)
    Q, _ = torch.linalg.qr(torch.randn(N, p, p, generator=g, dtype=torch.float64))
    lam = 10 ** (-16 * torch.rand(N, p, generator=g, dtype=torch.float64))
    lam[:, 0] = 10 ** (4 * torch.rand(N, generator=g, dtype=torch.float64) - 2)
    if p > 2:
        gap = 10 ** (-12 * torch.rand(N, generator=g, dtype=torch.float64))
        half = N // 2
        lam[:half, 2] = lam[:half, 1] * (1 + gap[:half])
        lam[half:, 1] = lam[half:, 0] * (1 - gap[half:])
    lam[:10], lam[10:20, 1:], lam[20:30] = 0, 0, 0.3
    P = Q @ torch.diag_embed(lam) @ Q.mT
    return 0.5 * (P + P.mT)


@pytest.mark.parametrize("p", [1, 2, 3, 4])
def test_eigenvalue_range_agrees_with_eigvalsh(p):
    from torchadp.optim.base import closed_form_range, eigenvalue_range

    P = _spectra(20000, p)
    ev = torch.linalg.eigvalsh(P).clamp(min=0)
    low, high = eigenvalue_range(P)
    scale = ev[:, -1].clamp(min=1e-300)
    assert ((low - ev[:, 0]).abs() / scale).max() < 1e-12
    assert ((high - ev[:, -1]).abs() / scale).max() < 1e-12
    assert torch.equal(low[:10], torch.zeros(10)) and torch.equal(high[10:20], ev[10:20, -1])
    if p <= 3:  # where the closed form is inexact eigvalsh answers, and only there
        exact = closed_form_range(P)[2]
        assert p == 1 or 0.01 < (~exact).double().mean() < 0.95
        assert torch.equal(low[~exact], ev[~exact, 0]) and torch.equal(high[~exact], ev[~exact, -1])
        assert ((low - ev[:, 0]).abs() / ev[:, 0].clamp(min=1e-300))[exact].max() < 1e-6
    if p > 3:
        with pytest.raises(ValueError, match="p <= 3"):
            closed_form_range(P)


def test_prediction_residual_is_the_filtered_residual_of_the_samples():
    """``E`` and ``YY`` against the integrals they stand for, by quadrature: second order in dt."""
    ell, T = 0.7, 2.0
    theta = torch.tensor([[[0.5], [-1.0]]], dtype=torch.float64)

    def phi(t):
        return np.array([np.sin(2 * t), 1 + 0.5 * np.cos(3 * t)])

    def y(t):
        return np.array([1.0 * np.sin(2 * t) - 0.8 * (1 + 0.5 * np.cos(3 * t)) + 0.3 * t])

    def filtered(g):
        return scipy.integrate.quad(lambda s: np.exp(-ell * (T - s)) * g(s), 0, T,
                                    epsabs=1e-13, limit=200)[0]

    YY = filtered(lambda s: y(s) @ y(s))
    E = filtered(lambda s: float(np.sum((y(s) - phi(s) @ theta[0].numpy()) ** 2)))
    errors = []
    for dt in (1e-2, 5e-3):
        est = theta.clone()
        law = ParameterEstimationError([est], gain=1.0, ell=ell)
        for k in range(round(T / dt) + 1):
            t = k * dt
            law.step(torch.tensor(phi(t)[None]), torch.tensor(y(t)[None]), dt, update=False)
        got = float(law.prediction_residual()[0])
        errors.append(abs(got - np.sqrt(E / YY)))
        assert abs(float(law.state[est]["YY"][0]) - YY) < 1e-3 * YY
    assert errors[0] < 1e-4 and 3.5 < errors[0] / errors[1] < 4.5
    fresh = ParameterEstimationError([theta.clone()], gain=1.0)
    assert torch.isinf(fresh.prediction_residual()).all()


def test_least_squares_form_contracts_every_excited_direction_alike():
    """P with eigenvalues 1 to 1e-8 held fixed, Q = P theta*: each step shrinks the error
    along eigenvalue lambda by exactly (lambda + delta) / ((1 + h g) lambda + delta); the
    paper's scalar law leaves the weak directions where they start."""
    g = torch.Generator().manual_seed(0)
    V, _ = torch.linalg.qr(torch.randn(4, 4, generator=g, dtype=torch.float64))
    lam = torch.tensor([1.0, 1e-2, 1e-5, 1e-8], dtype=torch.float64)
    P = (V * lam) @ V.T
    star = torch.randn(1, 4, 2, generator=g, dtype=torch.float64)
    Q = P @ star
    theta = torch.zeros(1, 4, 2, dtype=torch.float64)
    gain, dt, floor, steps = 1000.0, 1e-3, 1e-12, 30
    delta = floor * lam.sum() / 4
    for _ in range(steps):
        theta = least_squares_step(theta, P[None], Q, gain, dt, floor)
    shrink = ((lam + delta) / ((1 + gain * dt) * lam + delta)) ** steps
    # (to the solve's rounding: cond((1 + h g) P + delta I) is 2e8 here)
    torch.testing.assert_close(V.T @ (theta - star)[0], -(V.T @ star[0]) * shrink[:, None],
                               rtol=0, atol=1e-7)
    assert shrink.max() < 1e-8  # all four, the 1e-8 direction too
    scalar = torch.zeros(1, 4, 2, dtype=torch.float64)
    for _ in range(steps):
        scalar = law_step(scalar, P[None], Q, gain, dt)
    weak = (V.T @ (scalar - star)[0])[-1].norm() / (V.T @ star[0])[-1].norm()
    assert weak > 0.99
    # before any data the estimate stays; the unrolled solve is the same step
    torch.testing.assert_close(least_squares_step(star, 0 * P[None], 0 * Q, gain, dt, floor),
                               star, rtol=0, atol=1e-15)
    torch.testing.assert_close(least_squares_step(star, P[None], Q + 1, gain, dt, 1e-3, True),
                               least_squares_step(star, P[None], Q + 1, gain, dt, 1e-3))


def test_least_squares_form_settings_are_checked():
    theta = torch.zeros(1, 3, 1)
    with pytest.raises(ValueError, match="least_squares"):
        ParameterEstimationError([theta], gain=1.0, least_squares=0.0)
    with pytest.raises(ValueError, match="matrix"):
        ParameterEstimationError([theta], gain=torch.eye(3), least_squares=1e-9)
    law = ParameterEstimationError([theta], gain=1.0, least_squares=1e-9, krylov_dim=2)
    assert law.param_groups[0]["krylov_dim"] is None


def test_a_state_saved_without_the_target_energy_loads_with_an_unknown_residual():
    theta = torch.zeros(1, 2, 1, dtype=torch.float64)
    law = ParameterEstimationError([theta], gain=10.0)
    for k in range(3):
        law.step(torch.tensor([[1.0, float(k)]], dtype=torch.float64),
                 torch.tensor([[1.0]], dtype=torch.float64), 1e-2)
    saved = law.state_dict()
    del saved["state"][0]["YY"]
    law.load_state_dict(saved)
    assert torch.isinf(law.prediction_residual()).all()
    law.step(torch.tensor([[1.0, 3.0]], dtype=torch.float64),
             torch.tensor([[1.0]], dtype=torch.float64), 1e-2)
    assert torch.isinf(law.prediction_residual()).all() and torch.isfinite(theta).all()


def _recursive_pair(floor=1e-6, ell=0.5, p=5, B=2):
    """The least-squares form stepped densely and recursively on the same data."""
    theta = [torch.zeros(B, p, 2, dtype=torch.float64) for _ in range(2)]
    laws = [ParameterEstimationError([t], gain=50.0, ell=ell, least_squares=floor,
                                     recursive=r) for t, r in zip(theta, (False, True))]
    return theta, laws


def _features(t, p):
    return torch.sin(torch.linspace(1.0, 7.0, p, dtype=torch.float64) * t
                     + torch.arange(p, dtype=torch.float64))


def test_recursive_least_squares_keeps_the_inverse_and_reaches_the_estimate():
    """R stays (P + D)^-1 through forgetting, top-ups and a restart; on exact data the
    least-squares estimate Z reaches theta*, and theta closes on Z at exactly exp(-gain dt)
    a sample."""
    g = torch.Generator().manual_seed(3)
    p, dt = 5, 1e-3
    star = torch.randn(1, p, 2, generator=g, dtype=torch.float64)
    (dense, rec), (_, law) = _recursive_pair(p=p)
    assert law.param_groups[0]["recursive"] and "inverse" in law.STATE
    for i in range(1500):
        phi = _features(i * dt, p).expand(2, p)
        law.step(phi, (phi.unsqueeze(1) @ star).squeeze(1), dt)
        if i == 700:
            law.restart(torch.tensor([False, True]))
    state = law._state()
    P, _ = law.filtered_matrices()
    exact = torch.linalg.inv(P + torch.diag_embed(state["regulariser"]))
    assert float((state["inverse"] - exact).norm() / exact.norm()) < 1e-6  # cond(P + D): 1e8
    trace = P.diagonal(dim1=-2, dim2=-1).sum(-1, keepdim=True)
    ratio = state["regulariser"] / (1e-6 * trace / p)
    # run 0 is topped up to the target in turn; run 1's started afresh at the trace's steady
    # level, a multiple of I that stays one (forgetting with P) while above the target
    assert bool((ratio[0] <= 1 + 1e-12).all()) and bool((ratio[0] > 0.98).all())
    assert float(ratio[1].min()) > 1 and float(ratio[1].max() - ratio[1].min()) < 1e-12
    # (run 1 has 0.8 s of data since its restart: its weakest direction is still on its way)
    torch.testing.assert_close(state["ls_estimate"][0], star[0], rtol=0, atol=1e-5)
    before = rec.clone()
    phi = _features(1500 * dt, p).expand(2, p)
    law.step(phi, (phi.unsqueeze(1) @ star).squeeze(1), dt)
    Z = law._state()["ls_estimate"]  # theta' = -gain (theta - Z), exactly over the interval
    torch.testing.assert_close(rec - Z, (before - Z) * math.exp(-50.0 * dt), rtol=1e-12,
                               atol=1e-15)


def test_recursive_step_written_out_is_the_library_step():
    """The graph form (elementwise products, the unrolled solve) equals the eager one,
    with a run that starts afresh beside one that goes on."""
    from torchadp.optim.pee import recursive_least_squares_step as step
    g = torch.Generator().manual_seed(0)
    B, p, n = 2, 7, 3
    X = torch.randn(B, p, p, generator=g, dtype=torch.float64)
    P = X @ X.mT
    D = torch.rand(B, p, generator=g, dtype=torch.float64) + 0.1
    D[1] = 0  # run 1 starts afresh
    R0 = torch.linalg.inv(P + torch.diag_embed(D))
    R0[1] = torch.eye(p)  # (a fresh run's R)
    args = ((R0 + R0.mT) / 2, torch.randn(B, p, n, generator=g,  # symmetric, as the law's
            dtype=torch.float64), D, torch.randn(B, p, n, generator=g, dtype=torch.float64),
            torch.tensor([3.0, 5.0], dtype=torch.float64),
            torch.randn(B, p, n, generator=g, dtype=torch.float64),
            torch.randn(B, p, 2, generator=g, dtype=torch.float64), [0.3, 0.2],
            torch.randn(B, 2, n, generator=g, dtype=torch.float64),
            torch.tensor([50.0, 60.0], dtype=torch.float64), 1e-2, 0.9)
    for a, b in zip(step(*args), step(*args, unrolled=True)):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-12)
    for R in (step(*args)[0], step(*args, unrolled=True)[0]):  # exactly, both forms
        assert torch.equal(R, R.mT)
    R, Z, D_new, anchor, turn = step(*args)
    U, w = args[6], torch.tensor([0.3, 0.2], dtype=torch.float64)
    P_new = 0.9 * P * torch.tensor([1.0, 0.0], dtype=P.dtype)[:, None, None] + U @ torch.diag(
        w) @ U.mT  # a fresh run's P was zero
    torch.testing.assert_close(R @ (P_new + torch.diag_embed(D_new)),
                               torch.eye(p, dtype=R.dtype).expand(B, p, p), rtol=0, atol=1e-10)
    assert turn.tolist() == [4.0, 0.0]
    theta = args[5]  # run 0's coordinate 3 anchored anew at the estimate; run 1's all of them
    torch.testing.assert_close(anchor[0, 3], theta[0, 3], rtol=0, atol=0)
    torch.testing.assert_close(anchor[0, :3], args[3][0, :3], rtol=0, atol=0)
    torch.testing.assert_close(anchor[1], theta[1], rtol=0, atol=0)
    torch.testing.assert_close(D_new[1], torch.full((p,), 1e-2 * 60.0 / p / (1 - 0.9),
                                                    dtype=D.dtype), rtol=1e-14, atol=0)


def test_recursive_and_dense_least_squares_agree_and_hold_an_unexcited_direction():
    """Both steps reach the same estimate (to 1e-13 here); on data with one direction never
    excited (two equal features) both fit the data, the dense step leaves that direction
    where it was to rounding, the recursive one to 1e-4 of the estimate (8e-5: its
    regulariser's anchor is renewed one coordinate a sample, so it mixes the estimate's
    values of the last p samples)."""
    g = torch.Generator().manual_seed(1)
    p, dt = 6, 1e-3
    star = torch.randn(1, p, 2, generator=g, dtype=torch.float64)
    (dense, rec), laws = _recursive_pair(floor=1e-8, p=p)
    for i in range(3000):
        phi = _features(i * dt, p).expand(2, p).clone()
        phi[1, -1] = phi[1, 0]
        for law in laws:
            law.step(phi, (phi.unsqueeze(1) @ star).squeeze(1), dt)
    torch.testing.assert_close(rec[0], dense[0], rtol=0, atol=1e-10)
    for law in laws:
        assert float(law.prediction_residual()[1]) < 1e-6
    v = torch.zeros(p, dtype=torch.float64)
    v[0], v[-1] = 2 ** -0.5, -(2 ** -0.5)
    assert float((v @ dense[1]).norm()) < 1e-5
    assert float((v @ rec[1]).norm()) < 1e-4 * float(rec[1].norm())


def test_recursive_setting_is_checked():
    theta = torch.zeros(1, 40, 1)
    with pytest.raises(ValueError, match="recursive"):
        ParameterEstimationError([theta], gain=1.0, recursive="yes")
    with pytest.raises(ValueError, match="least_squares"):
        ParameterEstimationError([theta], gain=1.0, recursive=True)
    auto = ParameterEstimationError([theta], gain=1.0, least_squares=1e-9)
    small_p = ParameterEstimationError([torch.zeros(1, 8, 1)], gain=1.0, least_squares=1e-9)
    paper = ParameterEstimationError([theta], gain=1.0)
    assert [law.param_groups[0]["recursive"] for law in (auto, small_p, paper)] == [
        True, False, False]


def test_a_recursive_law_continues_from_its_saved_state_exactly():
    """The recursive step's state goes through state_dict; a state saved by the dense step
    loads as the dense step (the step its P, Q were followed with)."""
    def stepped(law, theta, start, stop):
        for i in range(start, stop):
            phi = _features(i * 1e-3, 40)[None]
            law.step(phi, phi[:, :2] * 2.0, 1e-3)
        return theta

    theta = torch.zeros(1, 40, 2, dtype=torch.float64)
    law = ParameterEstimationError([theta], gain=50.0, least_squares=1e-8)
    stepped(law, theta, 0, 50)
    buffer = io.BytesIO()
    torch.save(law.state_dict(), buffer)
    other = theta.clone()
    loaded = ParameterEstimationError([other], gain=50.0, least_squares=1e-8)
    buffer.seek(0)
    loaded.load_state_dict(torch.load(buffer))
    torch.testing.assert_close(stepped(loaded, other, 50, 80), stepped(law, theta, 50, 80),
                               rtol=0, atol=0)
    dense = ParameterEstimationError([theta.clone()], gain=50.0, least_squares=1e-8,
                                     recursive=False)
    as_saved = ParameterEstimationError([theta.clone()], gain=50.0, least_squares=1e-8)
    as_saved.load_state_dict(dense.state_dict())
    assert not as_saved.param_groups[0]["recursive"] and "inverse" not in as_saved.STATE


def test_a_fresh_recursive_run_holds_the_identity():
    """The recursive step starts a run afresh from ``R = I`` (its prior is then ``R`` scaled,
    as a run under way's is): at the first sample, after a restart of that run alone, and
    from a saved state that held ``R = 0`` for a fresh run."""
    theta = torch.zeros(2, 40, 2, dtype=torch.float64)
    law = ParameterEstimationError([theta], gain=50.0, least_squares=1e-8)
    eye = torch.eye(40, dtype=torch.float64).expand(2, 40, 40)
    for i in range(3):
        phi = _features(i * 1e-3, 40).expand(2, 40)
        law.step(phi, phi[:, :2] * 2.0, 1e-3)
    kept = law._state()["inverse"][0].clone()
    assert not torch.equal(kept, eye[0])
    law.restart(torch.tensor([False, True]))
    state = law._state()
    assert torch.equal(state["inverse"][0], kept) and torch.equal(state["inverse"][1], eye[1])
    saved = law.state_dict()
    saved["state"][0]["inverse"] = torch.zeros_like(state["inverse"])
    loaded = ParameterEstimationError([theta.clone()], gain=50.0, least_squares=1e-8)
    loaded.load_state_dict(saved)
    R = loaded._state()["inverse"]
    assert torch.equal(R[1], eye[1]) and not bool(R[0].any())  # run 0 was under way


def test_outer_sum_is_the_matrix_product():
    """``small.outer_sum``: ``U @ V`` of a few terms, as their outer products added in turn."""
    from torchadp.compile.small import outer_sum

    g = torch.Generator().manual_seed(1)
    U, V = torch.randn(3, 7, 4, generator=g), torch.randn(3, 4, 9, generator=g)
    torch.testing.assert_close(outer_sum(U, V), U @ V, rtol=1e-14, atol=1e-14)
    symmetric = outer_sum(U, U.mT)  # the same products in the same order: exactly symmetric
    assert torch.equal(symmetric, symmetric.mT)
