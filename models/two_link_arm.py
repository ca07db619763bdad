"""A fully actuated two-link arm simulated by MuJoCo: 4 states, 2 motors, a joint-space reference.

The arm hangs in a vertical plane (hinges about ``y``, gravity along ``-z``):
``x = (q1, q2, q1', q2')``, a motor on each joint. Its dynamics
``M(q) q'' + c(q, q') + g(q) + d q' = tau`` are what MuJoCo integrates; the
controller knows only that ``q`` integrates ``q'`` (:data:`A`) and a rough
constant input gain: ``M(0)^-1`` of the nominal masses, 30% low
(:func:`rough_input_gain`). The mass matrix makes the true gain ``M(q)^-1``
state-dependent, so a constant one is at best right on average; learning it
(``Identifier(..., input_set=...)``) takes that average from the data.

:func:`regressor` gives the identifier the terms the physics has:
gravity's ``sin q1``, ``sin(q1 + q2)``, the Coriolis terms' ``sin q2`` times
products of the joint rates, and the rates for the damping.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from torchadp.bases import Custom

#: the model: two capsule links of 0.3 m and 1 kg, joint damping 0.1, motors of gear 1
XML = """
<mujoco model="two_link_arm">
  <option timestep="0.0002" gravity="0 0 -9.81" integrator="RK4"/>
  <worldbody>
    <body name="upper" pos="0 0 0">
      <joint name="shoulder" type="hinge" axis="0 1 0" damping="0.1"/>
      <geom type="capsule" fromto="0 0 0 0 0 -0.3" size="0.03" mass="1"/>
      <body name="fore" pos="0 0 -0.3">
        <joint name="elbow" type="hinge" axis="0 1 0" damping="0.1"/>
        <geom type="capsule" fromto="0 0 0 0 0 -0.3" size="0.03" mass="1"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor joint="shoulder" gear="1" ctrllimited="true" ctrlrange="-20 20"/>
    <motor joint="elbow" gear="1" ctrllimited="true" ctrlrange="-20 20"/>
  </actuator>
</mujoco>
"""

n, m = 4, 2
#: what the controller knows of the dynamics: q' = the rates
A = np.block([[np.zeros((2, 2)), np.eye(2)], [np.zeros((2, 2)), np.zeros((2, 2))]])
#: the cost (2): the joint errors weighted above the rates'
Q = np.diag([100.0, 100.0, 1.0, 1.0])
R = np.eye(2) * 0.1
#: the controller's sample interval, s (5 MuJoCo steps)
DT = 1e-3


def model():
    """The MuJoCo model (``mujoco.MjModel``) of :data:`XML`."""
    import mujoco

    return mujoco.MjModel.from_xml_string(XML)


def input_gain(q) -> np.ndarray:
    """The true input gain at the posture ``q``: ``[0; M(q)^-1]``, ``(4, 2)`` (from MuJoCo)."""
    import mujoco

    mj = model()
    data = mujoco.MjData(mj)
    data.qpos[:] = q
    mujoco.mj_forward(mj, data)
    M = np.zeros((2, 2))
    mujoco.mj_fullM(mj, data, M)
    return np.vstack([np.zeros((2, 2)), np.linalg.inv(M)])


def rough_input_gain(given: float = 0.7) -> np.ndarray:
    """The gain a user gives: the true one at the rest posture, times ``given`` (30% low)."""
    return given * input_gain([0.0, 0.0])


def reference(t: torch.Tensor):
    """``(xd, xd')`` at times ``t (K,)``: each joint swings about the hanging posture."""
    w = torch.tensor([1.0, 1.7], dtype=t.dtype, device=t.device)
    a = torch.tensor([0.5, 0.4], dtype=t.dtype, device=t.device)
    phase = torch.tensor([0.0, 0.5], dtype=t.dtype, device=t.device)
    arg = t[:, None] * w + phase
    q, dq, ddq = a * torch.sin(arg), a * w * torch.cos(arg), -a * w * w * torch.sin(arg)
    return torch.cat([q, dq], -1), torch.cat([dq, ddq], -1)


def _features(x: torch.Tensor) -> torch.Tensor:
    q1, q2, d1, d2 = x.unbind(-1)
    s2 = torch.sin(q2)
    return torch.stack([torch.sin(q1), torch.sin(q1 + q2), s2 * d1 * d1, s2 * d2 * d2,
                        s2 * d1 * d2, d1, d2, torch.cos(q2)], -1)


def regressor() -> Custom:
    """The identifier's ``f(x)``: 8 terms of the arm's physics (see the module docstring)."""
    names = ["sin q1", "sin(q1+q2)", "sin q2 q1'^2", "sin q2 q2'^2", "sin q2 q1' q2'", "q1'",
             "q2'", "cos q2"]
    return Custom(_features, n, names)


def state(data) -> np.ndarray:
    """The controller's state from MuJoCo's: ``(qpos, qvel)``."""
    return np.concatenate([data.qpos, data.qvel])


def tracking_rms(t, x, last: float = 5.0) -> float:
    """The RMS of the joint-angle error over the last ``last`` seconds."""
    t = np.asarray(t)
    xd = reference(torch.as_tensor(t, dtype=torch.float64))[0].numpy()
    keep = t >= t[-1] - last + 1e-12
    e = (np.asarray(x) - xd)[keep, :2]
    return float(math.sqrt((e ** 2).sum(1).mean()))
