"""Indices into a run's recorded samples."""

from __future__ import annotations

import torch


def index_of(values: list, device):
    """``values`` (ascending) as an index: a slice where they are evenly spaced (a chunk's
    samples: views and copies, cheaper than gathers and scatters), else a tensor."""
    step = values[1] - values[0] if len(values) > 1 else 1
    if values and step > 0 and all(b - a == step for a, b in zip(values, values[1:])):
        return slice(values[0], values[-1] + 1, step)
    return torch.tensor(values, device=device)
