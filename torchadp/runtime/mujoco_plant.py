"""A plant simulated by MuJoCo, driven by the real plant's controller: :class:`MujocoPlant`."""

from __future__ import annotations

from typing import Callable

import numpy as np


def _qpos_qvel(data) -> np.ndarray:
    return np.concatenate([data.qpos, data.qvel])


def _into_ctrl(data, u) -> None:
    data.ctrl[:] = u


class MujocoPlant:
    """A MuJoCo model as a rig: measured every ``dt``, its motors held in between.

    :meth:`run` calls a controller (``u = controller(t, y)``, a
    :class:`~torchadp.SampledController`) at every sample ``t_i = i dt``
    with the measurement ``y = state(data)``, writes ``control(data, u)``, then
    calls the controller's ``housekeeping()`` and steps the physics
    ``dt / timestep`` times (an integer: ``ValueError`` otherwise) with that
    control held, as a rig's motors hold it. MuJoCo is an optional
    dependency (``pip install 'torchadp[mujoco]'``), imported here.

    Parameters
    ----------
    model : mujoco.MjModel, or str
        The model, or its MJCF XML text.
    dt : float
        The controller's sample interval, a whole number of the model's timesteps.
    state : callable, optional
        ``data -> (n,)`` array: the controller's state; default ``(qpos, qvel)``.
    control : callable, optional
        ``(data, u (m,))``: the control into the model; default ``data.ctrl[:] = u``.
    """

    def __init__(self, model, dt: float, state: Callable | None = None,
                 control: Callable | None = None):
        import mujoco

        from ..utils import validation as check

        self._mujoco = mujoco
        self.model = (mujoco.MjModel.from_xml_string(model) if isinstance(model, str)
                      else model)
        if not isinstance(self.model, mujoco.MjModel):
            raise ValueError(f"model must be a mujoco.MjModel or MJCF XML text, got "
                             f"{type(model).__name__}")
        self.dt = check.positive_float("dt", dt)
        timestep = float(self.model.opt.timestep)
        self.steps = round(self.dt / timestep)
        if self.steps < 1 or abs(self.steps * timestep - self.dt) > 1e-9 * self.dt:
            raise ValueError(f"dt must be a whole number of the model's timestep "
                             f"({timestep:g} s), got {dt!r}")
        for name, value in (("state", state), ("control", control)):
            if value is not None and not callable(value):
                raise ValueError(f"{name} must be callable or None, got {value!r}")
        self.state = state or _qpos_qvel
        self.control = control or _into_ctrl
        self.data = mujoco.MjData(self.model)

    def reset(self, qpos=None, qvel=None) -> None:
        """Back to the model's initial state, or ``qpos``, ``qvel`` given, at ``t = 0``."""
        self._mujoco.mj_resetData(self.model, self.data)
        if qpos is not None:
            self.data.qpos[:] = qpos
        if qvel is not None:
            self.data.qvel[:] = qvel
        self._mujoco.mj_forward(self.model, self.data)

    def run(self, controller, T: float, record_every: int = 1, realtime: bool = False) -> dict:
        """Samples from the data's time to ``T``: ``{'t', 'x', 'u', 'call_us'}``.

        ``t (K,)``, ``x (K, n)`` the measured states and ``u (K, m)`` the
        controls returned at them (run 0 of the controller's batch), every
        ``record_every`` samples; ``call_us`` every call's wall time, us.
        ``realtime=False``: a policy improvement's search is waited for before
        the next sample (:meth:`SampledController.wait_for_search
        <torchadp.SampledController.wait_for_search>`: the run does not depend
        on the machine's speed); ``True``: each sample waits for its time on
        the wall clock and nothing waits for a search, as on a rig.
        """
        import time

        clock, start = time.perf_counter, None
        step, model, data = self._mujoco.mj_step, self.model, self.data
        first = round(data.time / self.dt)
        samples = round(T / self.dt) - first
        ts, xs, us = [], [], []
        took = np.empty(samples + 1)
        for i in range(first, first + samples + 1):
            if realtime:
                start = clock() - (i - first) * self.dt if start is None else start
                while clock() < start + (i - first) * self.dt:
                    pass
            y = self.state(data)
            began = clock()
            u = controller(i * self.dt, y).numpy()[0]
            took[i - first] = (clock() - began) * 1e6
            self.control(data, u)
            if (i - first) % record_every == 0:
                ts.append(i * self.dt)
                xs.append(y)
                us.append(u)
            if hasattr(controller, "housekeeping"):
                controller.housekeeping()
                if not realtime and getattr(controller, "searching", False):
                    controller.wait_for_search()
            if i < first + samples:
                step(model, data, nstep=self.steps)
        return {"t": np.array(ts), "x": np.array(xs), "u": np.array(us), "call_us": took}
