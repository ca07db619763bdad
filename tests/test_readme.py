"""The README's quickstart runs and does what it says."""

import re
from pathlib import Path

import torch

README = Path(__file__).resolve().parents[1] / "README.md"


def test_quickstart_identifies_the_plant():
    text = README.read_text()
    block = re.search(r"## Quickstart.*?```python\n(.*?)```", text, re.S).group(1)
    scope = {}
    exec(compile(block, str(README), "exec"), scope)
    C_hat = scope["identifier"].C_hat
    truth = torch.tensor([[0.0, -1.0], [0.0, 0.0]], dtype=C_hat.dtype)
    assert (C_hat - truth).abs().max() < 1e-2
    assert scope["trajectory"].e[-1].abs().max() < 0.05
