"""A plant simulated by MuJoCo behind the real plant's controller: the adapter's clock, the arm."""

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")

from models import two_link_arm as arm  # noqa: E402
from torchadp.runtime.mujoco_plant import MujocoPlant  # noqa: E402


class Recording:
    """A controller that records what it is given and returns a fixed torque."""

    def __init__(self, u):
        self.u, self.seen = np.asarray(u, dtype=float), []

    def __call__(self, t, y):
        import torch

        self.seen.append((t, np.array(y)))
        return torch.tensor(self.u)[None]


def test_each_sample_steps_the_physics_dt_over_timestep_times_with_the_control_held():
    plant = MujocoPlant(arm.XML, arm.DT)
    plant.reset(qpos=[0.1, -0.2])
    free = mujoco.MjData(plant.model)  # the same physics stepped by hand, the same torque held
    free.qpos[:] = [0.1, -0.2]
    free.ctrl[:] = [0.3, -0.1]
    record = plant.run(Recording([0.3, -0.1]), T=0.05)
    assert plant.steps == 5 and plant.data.time == pytest.approx(0.05, abs=1e-12)
    mujoco.mj_step(plant.model, free, nstep=50 * 5)  # 50 samples of dt / timestep = 5 steps
    assert np.array_equal(plant.data.qpos, free.qpos) and np.array_equal(plant.data.qvel,
                                                                         free.qvel)
    assert record["t"].tolist() == pytest.approx([i * 1e-3 for i in range(51)])
    assert record["x"][0].tolist() == [0.1, -0.2, 0.0, 0.0]  # (qpos, qvel) at each sample


def test_a_sample_interval_off_the_timestep_grid_is_refused():
    with pytest.raises(ValueError, match="whole number of the model's timestep"):
        MujocoPlant(arm.XML, 1.1e-3)
    with pytest.raises(ValueError, match="MjModel or MJCF"):
        MujocoPlant(42, arm.DT)


def test_the_rough_gain_is_the_rest_posture_gain_30_percent_low():
    true = arm.input_gain([0.0, 0.0])
    assert np.allclose(arm.rough_input_gain(), 0.7 * true)
    # M(q)^-1 depends on the elbow: the constant gain is right at one posture only
    assert not np.allclose(arm.input_gain([0.0, 1.0]), true, rtol=0.05)


def test_learning_tracks_the_arm_ten_times_closer_than_the_baseline():
    """8 s eagerly, the identifier law alone (no policy improvement): the joint-angle rms over
    the last 2 s (the experiment's 20 s run with the improvement: 1.4e-3 of the baseline's)."""
    from experiments import mujoco_arm

    figures = {}
    for learn in (True, False):
        # (no policy improvement: its searches cost seconds each, the experiment runs them)
        sc = mujoco_arm.controller(learn, compile=False, improve=False)
        plant = MujocoPlant(arm.XML, arm.DT)
        plant.reset()
        record = plant.run(sc, 8.0, record_every=10)
        figures[learn] = arm.tracking_rms(record["t"], record["x"], last=2.0)
        sc.close()
    assert figures[True] < 0.1 * figures[False]
