"""What the online loop sends to a logger: scalar tags per run and the charts that group them."""

from __future__ import annotations

import math

#: log10 of a zero lambda_min is drawn at this floor (TensorBoard has no -inf)
LOG10_FLOOR = -30.0


def _log10(value: float) -> float:
    return math.log10(value) if value > 10 ** LOG10_FLOOR else LOG10_FLOOR


def _entries(tag, values) -> dict:
    """``{tag/i: v}`` for a list, ``{tag/i_j: v}`` for a list of lists."""
    out = {}
    for i, row in enumerate(values):
        if isinstance(row, list):
            out.update({f"{tag}/{i}_{j}": v for j, v in enumerate(row)})
        else:
            out[f"{tag}/{i}"] = row
    return out


def _metrics(b, prefix, x, xd, u, C_hat, W_hat, ex1, ex2):
    """Scalars of run ``b`` for the logger (one host transfer per tensor)."""
    out = {**_entries(f"{prefix}C_hat", C_hat[b].tolist()),
           **_entries(f"{prefix}W_hat", W_hat[b].tolist())}
    for name, sig in (("x", x), ("xd", xd), ("e", x - xd), ("u", u)):
        out.update({f"{prefix}signals/{name}{i}": v for i, v in enumerate(sig[b].tolist())})
    for name, ex in (("P1", ex1), ("P2", ex2)):
        value = float(ex[b])
        out[f"{prefix}excitation/lambda_min_{name}"] = value
        out[f"{prefix}excitation/log10_lambda_min_{name}"] = _log10(value)
    return out


def _truth_metrics(prefix, truth, names=("C_true", "W_true")):
    """The true values, logged at every logged step: a flat line beside each estimate.

    ``names``: the tags of ``C`` and ``W``; ``("C_hat", "W_hat")`` puts them under the
    estimates' own tags, for a run drawn beside the estimates.
    """
    out = {}
    for key, name in zip(("C", "W"), names):
        if key in truth:
            out.update(_entries(f"{prefix}{name}", truth[key].tolist()))
    return out


def _charts(prefix, p, n, l, truth):
    charts = {}
    for i in range(p):
        for j in range(n):
            tags = [f"{prefix}C_hat/{i}_{j}"] + ([f"{prefix}C_true/{i}_{j}"] if "C" in truth else [])
            charts[f"{prefix}identifier C[{i},{j}] (C_true: the truth)"] = tags
    for i in range(l):
        tags = [f"{prefix}W_hat/{i}"] + ([f"{prefix}W_true/{i}"] if "W" in truth else [])
        charts[f"{prefix}critic W[{i}] (W_true: the truth)"] = tags
    for i in range(n):
        charts[f"{prefix}tracking x{i}"] = [f"{prefix}signals/x{i}", f"{prefix}signals/xd{i}"]
    charts[f"{prefix}excitation, log10 lambda_min (-30: zero)"] = [
        f"{prefix}excitation/log10_lambda_min_P1", f"{prefix}excitation/log10_lambda_min_P2"]
    return charts
