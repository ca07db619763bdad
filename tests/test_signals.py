"""Probing signals against their closed forms."""

import math

import pytest
import torch

import torchadp as ta


def test_sum_of_sinusoids_is_its_formula_and_bounded():
    probe = ta.SumOfSinusoids(0.6, (3, 2), frequencies=[1.0, 2.5], seed=4)
    t = 0.7
    phi = probe.phases  # (3, 2, 2): run, input, frequency
    expected = 0.6 / 2 * (torch.sin(1.0 * t + phi[..., 0]) + torch.sin(2.5 * t + phi[..., 1]))
    torch.testing.assert_close(probe(t), expected, rtol=0, atol=1e-15)
    grid = probe.on_grid(torch.linspace(0, 50, 5001))
    assert grid.shape == (5001, 3, 2) and grid.abs().max() <= 0.6
    assert (grid[:, 0] - grid[:, 1]).abs().max() > 0.1  # runs are excited independently


def test_sum_of_sinusoids_is_reproducible_from_its_seed_and_fades_out():
    a, b, c = (ta.SumOfSinusoids(1.0, (2, 1), seed=s, until=4.0, fade_time=2.0) for s in (1, 1, 2))
    ts = torch.linspace(0, 6, 601)
    assert torch.equal(a.on_grid(ts), b.on_grid(ts)) and not torch.equal(a.on_grid(ts),
                                                                         c.on_grid(ts))
    assert a.frequencies.numel() == 8 and len(set(a.frequencies.tolist())) == 8
    free = ta.SumOfSinusoids(1.0, (2, 1), seed=1)
    # a half-cosine fade over [2, 4]: half at 3 s, zero from 4 s, untouched before 2 s
    torch.testing.assert_close(a(3.0), 0.5 * free(3.0), rtol=0, atol=1e-15)
    torch.testing.assert_close(a(1.5), free(1.5), rtol=0, atol=0)
    assert a.on_grid(ts[ts >= 4.0]).abs().max() == 0
    torch.testing.assert_close(a.on_grid(ts)[250], a(2.5), rtol=0, atol=1e-15)


def test_sum_of_sinusoids_state_dict_round_trip_and_bad_settings():
    a, b = ta.SumOfSinusoids(1.0, (2, 1), seed=1), ta.SumOfSinusoids(1.0, (2, 1), seed=9)
    b.load_state_dict(a.state_dict())
    assert torch.equal(a(1.3), b(1.3))
    for kwargs, word in ((dict(amplitude=-1.0), "amplitude"), (dict(shape=(0, 1)), "shape"),
                         (dict(frequencies=[1.0, 1.0]), "frequencies"),
                         (dict(n_frequencies=0), "n_frequencies"),
                         (dict(until=1.0, fade_time=2.0), "fade_time")):
        args = {"amplitude": 1.0, "shape": (1, 1), **kwargs}
        with pytest.raises(ValueError, match=word):
            ta.SumOfSinusoids(**args)


def test_vamvoudakis_lewis_probe_is_their_signal():
    probe = ta.VamvoudakisLewisProbe((2, 1), amplitude=0.5)
    s, c = math.sin, math.cos
    for t in (0.3, 2.0, 7.7):
        v = (s(t) ** 2 * c(t) + s(2 * t) ** 2 * c(0.1 * t) + s(-1.2 * t) ** 2 * c(0.5 * t)
             + s(t) ** 5 + s(1.12 * t) ** 2 + c(2.4 * t) * s(2.4 * t) ** 3)
        assert probe(t).shape == (2, 1)
        assert probe(t).flatten().tolist() == pytest.approx([0.5 * v, 0.5 * v], abs=1e-14)


def test_a_signal_at_a_float_time_takes_the_time_in_float64_whatever_the_default_dtype():
    """A float32 default once rounded ``t`` (12.3456789 s by 2e-7 s) before a float64 signal."""
    t = 12.3456789
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float32)
    try:
        for signal in (ta.SumOfSinusoids(0.5, (2, 1), seed=1, dtype=torch.float64),
                       ta.VamvoudakisLewisProbe((2, 1), dtype=torch.float64)):
            exact = signal.on_grid(torch.tensor([t], dtype=torch.float64))[0]
            assert torch.equal(signal(t), exact)
            assert not torch.equal(exact, signal.on_grid(torch.tensor([t]).double())[0])
    finally:
        torch.set_default_dtype(old)
