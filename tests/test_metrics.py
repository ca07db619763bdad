"""torchadp.metrics against closed forms."""

import math

import pytest
import torch

from torchadp import metrics

T = torch.linspace(0.0, 10.0, 1001)


def test_settling_time_and_time_to_reach_of_exponentials():
    rates = torch.tensor([1.0, 2.0, 0.1])
    err = torch.exp(-T[:, None] * rates)  # (K, 3)
    # exp(-r t) < 0.05 from t = ln(20) / r, on a 0.01 s grid; the slow run never gets there
    settle = metrics.settling_time(T, err, 0.05)
    assert settle[0] == pytest.approx(math.ceil(100 * math.log(20)) / 100)
    assert settle[1] == pytest.approx(math.ceil(100 * math.log(20) / 2) / 100)
    assert settle[2] is None
    assert metrics.time_to_reach(T, err, 0.05) == settle
    # a bump back above the threshold moves the settling time, not the first crossing
    bumped = err.clone()
    bumped[700, 0] = 1.0
    assert metrics.settling_time(T, bumped, 0.05)[0] == pytest.approx(7.01)
    assert metrics.time_to_reach(T, bumped, 0.05)[0] == settle[0]


def test_a_nan_sample_is_not_settled():
    err = torch.zeros(1001, 1)
    err[500] = math.nan
    assert metrics.settling_time(T, err, 0.1) == [pytest.approx(5.01)]


def test_rms_last_over_whole_periods_and_a_clipped_window():
    t = torch.arange(0, 4000) * 1e-3  # half-open: whole periods of the 1 Hz sine
    e = torch.stack([torch.sin(2 * math.pi * t), 2 * torch.cos(2 * math.pi * t)], -1)[:, None]
    # the window [t_end - 2, t_end] on this grid: 2001 samples of |e|^2 = 1 + 3 cos^2
    mean = (1 + 3 * torch.cos(2 * math.pi * t[t >= t[-1] - 2 - 1e-9]) ** 2).mean()
    assert metrics.rms_last(t, e, 2.0).item() == pytest.approx(mean.sqrt().item(), rel=1e-12)
    assert metrics.rms_last(t, e, 2.0).item() == pytest.approx(math.sqrt(2.5), rel=1e-3)
    # longer than the run: all of it
    assert metrics.rms_last(t, e, 100.0).item() == pytest.approx(math.sqrt(2.5), rel=1e-3)
    with pytest.raises(ValueError, match="window must be a finite number of seconds > 0"):
        metrics.rms_last(t, e, 0.0)


def test_min_after_and_an_empty_window():
    series = torch.stack([T, -T], -1)
    assert metrics.min_after(T, series, 2.5).tolist() == [2.5, -10.0]
    assert torch.isnan(metrics.min_after(T, series, 11.0)).all()


def test_tracking_cost_of_exponentials():
    e = torch.exp(-T)[:, None, None] * torch.tensor([1.0, 2.0])  # e^T Q e = 3 exp(-2t) * 2
    u = torch.exp(-T)[:, None, None]                               # u^T R u = 4 exp(-2t)
    cost = metrics.tracking_cost(T, e, u, [[2.0, 0.0], [0.0, 0.5]], [[4.0]])
    exact = (2 * 1 + 0.5 * 4 + 4) * (1 - math.exp(-20)) / 2
    assert cost.item() == pytest.approx(exact, rel=1e-4)  # trapezoidal, h = 0.01


def test_relative_error_and_shape_checks():
    truth = torch.tensor([[3.0, 0.0], [0.0, 4.0]])
    est = torch.zeros(2, 3, 2, 2)
    est[1] = truth
    err = metrics.relative_error(est, truth)
    assert err.shape == (2, 3) and err[0].tolist() == [1.0] * 3 and err[1].tolist() == [0.0] * 3
    with pytest.raises(ValueError, match="truth must be non-zero"):
        metrics.relative_error(est, torch.zeros(2, 2))
    with pytest.raises(ValueError, match=r"error must be \(K, B, \.\.\.\)"):
        metrics.settling_time(T, torch.zeros(5, 1), 0.1)
