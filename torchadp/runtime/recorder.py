"""The recorder: what the online loop keeps of a run, every ``record_every`` samples."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from ..utils.indexing import index_of


@dataclass
class Trajectory:
    """Signals recorded every ``record_every`` steps (time first, then batch).

    ``t (K,)``, ``x``, ``xd``, ``e`` ``(K, B, n)`` (true state, not the
    measurement), ``u (K, B, m)``, ``C_hat (K, B, p, n)``, ``W_hat (K, B, l)``,
    ``excitation_identifier``, ``excitation_critic`` ``(K, B)`` (``lambda_min``
    of ``P1``, ``P2``), plus ``steps`` and ``wall_s`` of the run; ``extra``
    holds ``'masked'`` (run -> (step, time, signal)) and ``'first_step_s'``.
    """

    t: torch.Tensor
    x: torch.Tensor
    xd: torch.Tensor
    u: torch.Tensor
    C_hat: torch.Tensor
    W_hat: torch.Tensor
    excitation_identifier: torch.Tensor
    excitation_critic: torch.Tensor
    steps: int = 0
    wall_s: float = 0.0
    extra: dict = field(default_factory=dict)

    @property
    def e(self) -> torch.Tensor:
        """The tracking error ``x - xd``, ``(K, B, n)``."""
        return self.x - self.xd

    def trimmed(self, samples: int) -> "Trajectory":
        """A copy holding the first ``samples`` recorded samples only."""
        cut = {name: value[:samples].clone() for name, value in vars(self).items()
               if isinstance(value, torch.Tensor)}
        return Trajectory(**cut, steps=self.steps, wall_s=self.wall_s, extra=dict(self.extra))


class Recorder:
    """Keeps every ``every``-th sample of a run in a :class:`Trajectory` allocated for all of it.

    Parameters
    ----------
    ts : Tensor (N + 1,)
        The sample times of the run.
    every : int
        Samples between records.
    shapes : dict
        ``{'B', 'n', 'm', 'p', 'l'}``; ``like`` gives dtype and device.
    track_error : bool
        Keep :attr:`error_scale`, the largest recorded ``|e|`` of each run (the
        policy improvement's reach).
    """

    def __init__(self, ts, every: int, shapes: dict, like: torch.Tensor, track_error: bool):
        B, n, m, p, l = (shapes[k] for k in "Bnmpl")
        K = (ts.shape[0] - 1) // every + 1
        new = like.new_empty
        self.every, self.track_error = every, track_error
        self.trajectory = Trajectory(
            t=ts[::every][:K].to(dtype=like.dtype, device=like.device),
            x=new(K, B, n), xd=new(K, B, n), u=new(K, B, m),
            C_hat=new(K, B, p, n), W_hat=new(K, B, l),
            excitation_identifier=new(K, B), excitation_critic=new(K, B))
        self.error_scale = like.new_zeros(B)

    def rows(self, steps) -> list:
        """Which of the samples ``steps`` are recorded: their positions in ``steps``."""
        return [r for r, i in enumerate(steps) if i % self.every == 0]

    def book(self, steps, rows, x, xd, u, C_hat, W_hat, lam) -> None:
        """Record the samples ``steps[r]`` for ``r`` in ``rows``.

        ``x``, ``u``, ``C_hat``, ``W_hat`` hold all of ``steps`` along their
        first dimension, ``xd`` the reference table of the run; ``lam`` is
        ``{'P1': ..., 'P2': ...}`` of ``lambda_min`` there, ``(R, B)`` each.
        """
        rec = self.trajectory
        ks = index_of([steps[r] // self.every for r in rows], x.device)
        idx = index_of(rows, x.device)
        ref_idx = index_of([steps[r] for r in rows], x.device)
        rec.x[ks], rec.xd[ks], rec.u[ks] = x[idx], xd[ref_idx], u[idx]
        rec.C_hat[ks], rec.W_hat[ks] = C_hat[idx], W_hat[idx]
        rec.excitation_identifier[ks] = lam["P1"][idx]
        rec.excitation_critic[ks] = lam["P2"][idx]
        if self.track_error:
            e = x[idx] - xd[ref_idx]
            self.error_scale = torch.maximum(self.error_scale, e.norm(dim=-1).amax(0))

    def book_excitation(self, name: str, steps, lam) -> None:
        """Record ``lam (R, B)``, ``lambda_min`` of ``P1`` or ``P2`` (``name``) at the samples
        ``steps``, afterwards: :meth:`book` took them with placeholders."""
        rows = self.rows(steps)
        ks = index_of([steps[r] // self.every for r in rows], lam.device)
        field = "excitation_identifier" if name == "P1" else "excitation_critic"
        getattr(self.trajectory, field)[ks] = lam[index_of(rows, lam.device)]

    def state_dict(self, samples: int | None = None) -> dict:
        """The recorded signals; with ``samples``, their first ``samples`` records only (copies:
        a checkpoint holds what was recorded, not the room kept for the rest of the run), and
        the sample times ``t`` whole (they say how long the run is)."""
        kept = self.trajectory if samples is None else self.trajectory.trimmed(samples)
        return {k: self.trajectory.t if k == "t" else v
                for k, v in vars(kept).items() if isinstance(v, torch.Tensor)}

    def load_state_dict(self, tensors: dict) -> None:
        """Put back :meth:`state_dict`'s records (all of the run's, or its first ones)."""
        x, room = tensors["x"], self.trajectory.x
        run = (len(tensors["t"]), *x.shape[1:])
        if run != tuple(room.shape) or len(x) > len(room):
            raise ValueError(f"checkpoint holds a run of shape {run} but this loop records "
                             f"{tuple(room.shape)}: build the loop with the checkpoint's "
                             f"settings")
        for key, value in tensors.items():
            getattr(self.trajectory, key)[:len(value)].copy_(value)
