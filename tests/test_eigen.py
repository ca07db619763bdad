"""The records' warm-started ``lambda_min`` against spectra known in closed form."""

import math

import pytest
import torch

from torchadp.utils import eigen

EPS = torch.finfo(torch.float64).eps


def _matrices(spectra, angle, seed=0):
    """``Q_r diag(spectra[r]) Q_r^T`` for ``spectra (R, B, p)``, ``Q_r = Q_0 G^r`` with ``G``
    a rotation by ``angle`` in each of the planes ``(2i, 2i+1)`` and then ``(2i+1, 2i+2)``."""
    R, B, p = spectra.shape
    g = torch.Generator().manual_seed(seed)
    Q = torch.linalg.qr(torch.randn(B, p, p, generator=g, dtype=torch.float64)).Q
    G = torch.eye(p, dtype=torch.float64)
    c, s = math.cos(angle), math.sin(angle)
    for first in (0, 1):
        step = torch.eye(p, dtype=torch.float64)
        for i in range(first, p - 1, 2):
            step[i:i + 2, i:i + 2] = torch.tensor([[c, -s], [s, c]])
        G = G @ step
    out = []
    for r in range(R):
        out.append(Q @ torch.diag_embed(spectra[r]) @ Q.mT)
        Q = Q @ G
    return torch.stack(out)


def test_lambda_min_of_a_drifting_sequence_is_certified_to_its_tolerance(monkeypatch):
    R, B, p = 30, 3, 40
    full, eigh = [], torch.linalg.eigh
    monkeypatch.setattr(torch.linalg, "eigh", lambda A: full.append(A.shape[-1] == p) or eigh(A))
    t = torch.arange(R, dtype=torch.float64)[:, None, None]
    base = torch.logspace(-3, 1, p, dtype=torch.float64).expand(R, B, p).clone()
    spectra = base * (1 + 0.02 * torch.sin(0.3 * t + torch.arange(p)))
    spectra[:, 1, :5] = 0.0  # a run not yet excited in five directions
    spectra[:, 2, 0] = 1e-6 * (1 + t[:, 0, 0])  # one weak direction, growing
    P = _matrices(spectra, angle=0.01)
    lam, start = eigen.smallest_eigenvalues(P)
    truth = spectra.amin(-1)
    tol = torch.maximum(eigen.RTOL * truth, eigen.ATOL_EPS * EPS * torch.linalg.matrix_norm(P))
    assert lam.shape == (R, B) and start.vectors.shape == (B, p, eigen.BLOCK)
    assert sum(full) == 1  # the first matrices alone: the others warm-started and certified
    # within the certified tolerance, and the rounding of the matrices themselves
    assert bool(((lam - truth).abs() <= tol + 64 * EPS * spectra.amax(-1)).all())
    assert float((lam[:, 0] / truth[:, 0] - 1).abs().max()) < 1e-10
    assert float(lam[:, 1].max()) < 1e-13  # (clamped at 0 where rounding leaves it negative)


def test_a_new_lowest_direction_outside_the_block_is_found_and_the_start_refreshed():
    # the block carries e_0 .. e_7 exactly: the inverse iteration never sees e_{p-1}, the
    # certificate fails, and eigh gives the value and a start that holds the new direction
    p = 24
    low = torch.linspace(1.0, 3.0, p, dtype=torch.float64)
    before = torch.diag(low)[None]
    after = low.clone()
    after[-1] = 0.25
    lam0, start = eigen.smallest_eigenvalue(before)
    assert float(lam0[0]) == 1.0
    lam1, start = eigen.smallest_eigenvalue(torch.diag(after)[None], start)
    assert float(lam1[0]) == pytest.approx(0.25, rel=1e-14)
    assert float(start.vectors[0, -1, :].abs().max()) == pytest.approx(1.0, rel=1e-12)


def test_the_first_call_is_eighs_and_a_wrong_input_or_start_is_refused():
    P = _matrices(torch.linspace(0.5, 4.0, 12, dtype=torch.float64)[None, None], 0.0)[0]
    lam, start = eigen.smallest_eigenvalue(P, block=3)
    assert float(lam[0]) == pytest.approx(0.5, rel=1e-13) and start.vectors.shape == (1, 12, 3)
    with pytest.raises(ValueError, match="square"):
        eigen.smallest_eigenvalue(P[..., :5])
    with pytest.raises(ValueError, match="start"):
        eigen.smallest_eigenvalue(P[..., :6, :6], start)
    with pytest.raises(ValueError, match="block"):
        eigen.smallest_eigenvalue(P, block=0)
