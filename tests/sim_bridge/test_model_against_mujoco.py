"""The drift model's contact geometry against MuJoCo's placed bike (an independent computation:
MuJoCo's own ellipsoid-plane collision and the placement's contact solve, sim_bridge.plant.placement).

The extended model (``trail_geometry_factor = 1``) puts the front contact, the frame's pitch
and the COM where the fork's exact knife-edge geometry says (:func:`sttw_stack.model.drift.fork_geometry`).
Those sub-millimetre shifts are what biased the EKF's friction estimate by +3-6 %: at 21 deg of
roll a millimetre of a moment arm is ~1 % of mu (docs/drift_model.md, "Against MuJoCo").
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_bridge.plant.frames import attitude_zxy
from sim_bridge.plant.measure import tire_contact_point
from sim_bridge.plant.mjcf import SimOptions
from sim_bridge.plant.mujoco_plant import Plant
from sttw_stack.core.params import VehicleParams
from sttw_stack.model import DriftModel

#: (steer, roll) rad: the steady drift's -15 deg / 21 deg, both turn directions, steer alone, roll alone.
POSES = [(-0.265, 0.375), (0.265, -0.375), (0.2, 0.3), (-0.4, 0.45), (0.3, 0.0), (0.0, 0.4)]


def _mujoco_geometry(plant: Plant, delta: float, phi: float) -> tuple[np.ndarray, float, np.ndarray]:
    """MuJoCo's front contact (x, y), pitch (nose up) and COM relative to the rear contact, paper body
    axes."""
    plant.set_state(np.array([delta, phi, 0.0, 0.0, 0.0]), np.zeros(2))
    m, d, ix = plant.model, plant.data, plant.index
    yaw, _, pitch = attitude_zxy(d.xmat[ix.frame].reshape(3, 3))
    c, s = math.cos(yaw), math.sin(yaw)
    to_body = np.diag([1.0, -1.0, -1.0]) @ np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    rear = tire_contact_point(m, d, ix.rear_geom)
    front = to_body @ (tire_contact_point(m, d, ix.front_geom) - rear)
    com = to_body @ (d.subtree_com[ix.frame] - rear)
    return front[:2], -pitch, com


@pytest.fixture(scope="module")
def extended() -> DriftModel:
    return DriftModel(VehicleParams().replace(front_gyro_factor=1.0, trail_geometry_factor=1.0))


def test_front_contact_and_pitch_match_a_thin_tyred_mujoco_bike_to_20_um(extended: DriftModel) -> None:
    # 0.5 mm half-width tyres: MuJoCo's ellipsoid is then a knife edge to ~1 um at these rolls
    plant = Plant(VehicleParams(), options=SimOptions(tire_half_width_m=5e-4))
    paper = DriftModel(VehicleParams())
    for delta, phi in POSES:
        front, pitch, _ = _mujoco_geometry(plant, delta, phi)
        x = np.array([delta, phi, 0.0, 1.0, -20.0])
        geo = extended.geometry(x)
        np.testing.assert_allclose(geo["r_f"], front, atol=2e-5, err_msg=f"{delta}, {phi}")
        assert geo["pitch"] == pytest.approx(pitch, abs=5e-5)
        # the paper's model has the contact at (b, 0) and no pitch: off by millimetres here
        np.testing.assert_array_equal(paper.geometry(x)["r_f"], [VehicleParams().wheelbase_m, 0.0])
    front, pitch, _ = _mujoco_geometry(plant, -0.265, 0.375)
    assert front[0] < VehicleParams().wheelbase_m - 6e-3 and pitch > 5e-3  # measured 7.5 mm behind, 5.4 mrad


def test_com_of_the_model_is_within_the_forks_mass_shift_of_mujocos(extended: DriftModel) -> None:
    # The model's COM is fixed in the rear frame; MuJoCo's moves with the fork and front wheel
    # (11 % of the mass) as they steer: measured up to 0.5 mm at these poses.
    plant = Plant(VehicleParams(), options=SimOptions(tire_half_width_m=5e-4))
    for delta, phi in POSES:
        _, _, com = _mujoco_geometry(plant, delta, phi)
        x = np.array([delta, phi, 0.0, 1.0, -20.0])
        np.testing.assert_allclose(extended.geometry(x)["r_g"], com, atol=7e-4, err_msg=f"{delta}, {phi}")
