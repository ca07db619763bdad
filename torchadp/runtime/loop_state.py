"""The loop's online state as one dict: the last good state, checkpoints and resume."""

from __future__ import annotations

import time
from pathlib import Path

import torch

from ..compile import internals
from ..utils.checkpoint import save_atomic


class CheckpointState:
    """The checkpoint role of :class:`~torchadp.OnlineLoop` (a mixin on its roles' state).

    The plant's state (:class:`~torchadp.runtime.simulator.SimulatedPlant`) and the
    controller's (:class:`~torchadp.runtime.controller_state.ControllerState`) as one
    flat dict; the copy of the last good one the fault guard puts back;
    :meth:`state_dict` and :meth:`load_state_dict` over every role.
    """

    @property
    def _records_taken(self) -> int:
        """How many samples the recorder holds: every ``record_every``-th of those taken."""
        return self.step // self.record_every + 1 if self.step >= 0 else 0

    def _live(self) -> dict:
        """References to every tensor that changes from step to step: the plant's and the controller's."""
        return {"x": self.sim.x, **self.sampled.live()}

    def _keep_good(self):
        """Remember the state as the last good one.

        ``x``, ``u`` and the law states are replaced, not changed in place, at
        each step, so references keep them; the estimates and the identifier's
        filters change in place and are copied, in one batched copy.
        """
        internals.copy_all_(list(self._good_copies.values()),
                            list(self.sampled.inplace.values()))
        good = self._live()
        good.update(self._good_copies)
        self._good, self._good_step = good, self.step

    def _put(self, values: dict, rows=None):
        """Write ``values`` back into the online state (only ``rows`` if given)."""
        values = dict(values)
        x = values.pop("x", None)
        if x is not None:
            self.sim.x = x if rows is None else torch.where(rows.view(-1, 1), x, self.sim.x)
        self.sampled.put(values, rows)

    def state_dict(self) -> dict:
        """Everything needed to continue this run exactly (see the class docstring)."""
        self._book_ranges()  # (records solved beside the loop: booked first)
        noise = self.measurement_noise
        return {
            "metadata": self.metadata, "step": self.step, "x": self.x, "wall_s": self._wall(),
            **self.sampled.state_dict(),
            "noise": noise.state_dict() if hasattr(noise, "state_dict") else None,
            "trajectory": self.recorder.state_dict(self._records_taken),
            "masked": dict(self.masked), "alive": self.alive,
            **self.monitor.state_dict(), "error_scale": self.error_scale,
            "improvement": None if self.improvement is None else self.improvement.state_dict(),
        }

    def load_state_dict(self, state: dict) -> None:
        """Continue from :meth:`state_dict` of a loop built with the same arguments."""
        self.recorder.load_state_dict(state["trajectory"])
        self.step, self.wall_s = state["step"], state["wall_s"]
        self.sim.x = state["x"]
        self.sampled.load_state_dict(state)
        if state["noise"] is not None:
            self.measurement_noise.load_state_dict(state["noise"])
        self.masked, self.alive = dict(state["masked"]), state["alive"]
        self._all_alive = bool(self.alive.all())
        self.monitor.load_state_dict(state)
        # (checkpoints from before the policy improvement hold neither)
        self.recorder.error_scale = state.get("error_scale", self.recorder.error_scale)
        if self.improvement is not None and state.get("improvement") is not None:
            self.improvement.load_state_dict(state["improvement"])
        self._keep_good()

    def _wall(self) -> float:
        return self.wall_s + (time.perf_counter() - self._started if self._started else 0)

    def save_checkpoint(self, path=None) -> Path:
        """Write :meth:`state_dict` atomically to ``path`` (default: ``checkpoint_path``)."""
        path = path or self.checkpoint_path
        if path is None:
            raise ValueError("save_checkpoint needs a path (or a checkpoint_path for the loop)")
        return save_atomic(self.state_dict(), path)

    def _leave_inference(self):
        """Swap the tensors made under ``inference_mode`` for ordinary ones.

        The loop runs in inference mode (cheaper per operation than
        ``no_grad``); what it leaves behind must stay usable by ordinary code,
        in-place operations and autograd included.
        """
        for key, value in self._live().items():
            if isinstance(value, torch.Tensor) and torch.is_inference(value):
                self._put({key: value.clone()})
        self.monitor.peak = {k: v.clone() for k, v in self.monitor.peak.items()}
        self._keep_good()
