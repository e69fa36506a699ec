"""sim_bridge.plant.frames: the MuJoCo <-> paper conversions, the Z-X-Y attitude and its rates."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from sim_bridge.plant.frames import (
    attitude_zxy,
    body_rates_from_euler,
    local_to_frd,
    mujoco_to_paper_world,
    paper_attitude,
    paper_to_mujoco_world,
    rates_zxy,
    rot_x,
    rot_y,
    rot_z,
    world_to_body_xy,
)

RNG_ANGLES = np.random.default_rng(7).uniform([-math.pi, -1.2, -0.6], [math.pi, 1.2, 0.6], size=(20, 3))


def test_world_flip_and_frd_flip() -> None:
    np.testing.assert_array_equal(mujoco_to_paper_world([1.0, 2.0, 3.0]), [1.0, -2.0, -3.0])
    np.testing.assert_array_equal(
        paper_to_mujoco_world(mujoco_to_paper_world([0.3, -0.4, 5.0])), [0.3, -0.4, 5.0]
    )
    # MuJoCo's gravity (z up world: 0, 0, -g) points along the paper's +Z (down).
    np.testing.assert_array_equal(mujoco_to_paper_world([0.0, 0.0, -9.81]), [0.0, 0.0, 9.81])
    # Frame-local "left, up" is FRD "-right, -down".
    np.testing.assert_array_equal(local_to_frd([1.0, 1.0, 1.0]), [1.0, -1.0, -1.0])


@pytest.mark.parametrize("yaw, roll, pitch", RNG_ANGLES.tolist())
def test_attitude_zxy_inverts_the_composition(yaw: float, roll: float, pitch: float) -> None:
    rot = rot_z(yaw) @ rot_x(roll) @ rot_y(pitch)
    assert attitude_zxy(rot) == pytest.approx((yaw, roll, pitch), abs=1e-12)
    assert paper_attitude(rot) == pytest.approx((roll, -pitch, -yaw), abs=1e-12)


def test_paper_signs_of_lean_and_turn() -> None:
    """Leaning right and heading right (clockwise from above) are positive in the paper's signs."""
    lean_right = rot_x(0.2)  # MuJoCo: +x rotation moves the frame's up axis toward -y = right
    assert lean_right[1, 2] < 0  # the frame's z axis has a negative world y (right) component
    assert paper_attitude(lean_right)[0] == pytest.approx(0.2)
    turned_right = rot_z(-0.3)  # forward axis toward MuJoCo -y = the paper's +Y
    assert mujoco_to_paper_world(turned_right[:, 0])[1] > 0
    assert paper_attitude(turned_right)[2] == pytest.approx(0.3)


def _omega_world(euler: Callable[[float], np.ndarray], t: float, h: float = 1e-6) -> np.ndarray:
    """World angular velocity of R(t) by central differences: [w]x = dR/dt R^T."""
    rdot = (euler(t + h) - euler(t - h)) / (2 * h)
    skew = rdot @ euler(t).T
    return np.array([skew[2, 1], skew[0, 2], skew[1, 0]])


@pytest.mark.parametrize("yaw, roll, pitch", RNG_ANGLES[:8].tolist())
def test_rates_match_a_differentiated_rotation(yaw: float, roll: float, pitch: float) -> None:
    """rates_zxy and body_rates_from_euler against the numerical derivative of Rz Rx Ry."""
    yawdot, rolldot, pitchdot = 0.7, -1.3, 0.4

    def rot(t: float) -> np.ndarray:
        return rot_z(yaw + yawdot * t) @ rot_x(roll + rolldot * t) @ rot_y(pitch + pitchdot * t)

    omega_world = _omega_world(rot, 0.0)
    assert rates_zxy(omega_world, rot(0.0)) == pytest.approx((yawdot, rolldot, pitchdot), abs=1e-8)
    # FRD body rates: the frame-local angular velocity with y and z flipped; Euler rates in paper signs.
    frd = local_to_frd(rot(0.0).T @ omega_world)
    np.testing.assert_allclose(
        body_rates_from_euler(roll, -pitch, rolldot, -pitchdot, -yawdot), frd, atol=1e-8
    )


def test_body_rates_of_a_rolled_yawing_frame() -> None:
    """Zero pitch: (phidot, psidot sin phi, psidot cos phi), the relation the drift test relies on."""
    phi, psidot = 0.4, 1.5
    np.testing.assert_allclose(
        body_rates_from_euler(phi, 0.0, 0.0, 0.0, psidot),
        [0.0, psidot * math.sin(phi), psidot * math.cos(phi)],
        atol=1e-15,
    )


def test_world_to_body_xy() -> None:
    # Heading 0.5 rad right of +X (MuJoCo yaw -0.5): a world vector along that heading is body +x.
    heading = 0.5
    along = paper_to_mujoco_world([math.cos(heading), math.sin(heading), 0.0])
    assert world_to_body_xy(along, -heading) == pytest.approx((1.0, 0.0), abs=1e-15)
    right = paper_to_mujoco_world([-math.sin(heading), math.cos(heading), 7.0])  # z is ignored
    assert world_to_body_xy(right, -heading) == pytest.approx((0.0, 1.0), abs=1e-15)
