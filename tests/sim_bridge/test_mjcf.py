"""The compiled MJCF: names, Table I figures, friction arrangement, every scene steps cleanly."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from sttw_stack.params import VehicleParams

from sim_bridge import PatchFloor, TileFloor, UniformFloor, build_model, measure_table_one
from sim_bridge.plant import Plant

TABLE_ONE_KEYS = [
    "mass_kg", "com_to_rear_contact_m", "com_height_m", "ixx_kg_m2", "izz_kg_m2",
    "front_wheel_inertia_kg_m2", "rear_wheel_inertia_kg_m2", "wheel_radius_m",
    "wheelbase_m", "trail_m", "caster_deg",
]


@pytest.mark.parametrize(
    "params",
    [VehicleParams(), VehicleParams(mass_kg=6.0, com_height_m=0.22, wheelbase_m=0.45, caster_deg=20.0, ixx_kg_m2=0.04)],
    ids=["table1", "modified"],
)
def test_table_one_figures_within_one_percent(params: VehicleParams) -> None:
    measured = measure_table_one(build_model(params))
    for key in TABLE_ONE_KEYS:
        expected = getattr(params, key)
        assert measured[key] == pytest.approx(expected, rel=0.01), key
    assert measured["rear_wheel_radius_m"] == pytest.approx(params.wheel_radius_m, rel=0.01)
    assert abs(measured["ixz_kg_m2"]) < 1e-3 * params.ixx_kg_m2


def test_wheel_inertia_is_body_inertia_not_armature() -> None:
    model = build_model()
    assert np.all(model.dof_armature == 0.0)
    wheel = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "rear_wheel")
    assert max(model.body_inertia[wheel]) == pytest.approx(VehicleParams().rear_wheel_inertia_kg_m2, rel=1e-6)


def test_names_exist() -> None:
    model = build_model()
    for obj, names in [
        (mujoco.mjtObj.mjOBJ_BODY, ["frame", "fork", "front_wheel", "rear_wheel"]),
        (mujoco.mjtObj.mjOBJ_JOINT, ["root", "steer", "front_spin", "rear_spin"]),
        (mujoco.mjtObj.mjOBJ_GEOM, ["front_tire", "rear_tire"]),
        (mujoco.mjtObj.mjOBJ_SITE, ["imu"]),
        (mujoco.mjtObj.mjOBJ_ACTUATOR, ["steer", "rear_drive"]),
    ]:
        for name in names:
            assert mujoco.mj_name2id(model, obj, name) >= 0, name
    root = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "root")
    assert model.jnt_type[root] == mujoco.mjtJoint.mjJNT_FREE


def test_qpos0_upright_at_origin_heading_x() -> None:
    model = build_model()
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    frame = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "frame")
    np.testing.assert_allclose(data.xmat[frame].reshape(3, 3), np.eye(3), atol=1e-12)
    measured = measure_table_one(model)
    assert measured["com_to_rear_contact_m"] == pytest.approx(0.164, rel=1e-6)
    # Rear contact at the origin: the rear axle is straight above it at height r.
    assert data.xpos[frame] == pytest.approx([0.0, 0.0, 0.1], abs=1e-12)


SCENES = {
    "uniform": UniformFloor(0.3),
    "tiles": TileFloor(extent_m=3.0, seed=3),
    "patch": PatchFloor(0.3, 0.15, line_x_m=1.0, extent_m=5.0),
}


@pytest.mark.parametrize("name", list(SCENES))
def test_every_scene_compiles_and_steps_without_warnings(name: str) -> None:
    model = build_model(floor=SCENES[name])
    data = mujoco.MjData(model)
    data.qvel[0] = 1.0
    data.ctrl[:] = [0.1, -10.0]
    mujoco.mj_step(model, data, nstep=500)
    assert np.all(data.warning.number == 0)
    assert np.all(np.isfinite(data.qpos))


def _tire_contact_mu(plant: Plant, geom_name: str) -> list[float]:
    m, d = plant.model, plant.data
    gid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, geom_name)
    return [float(d.contact[i].friction[0]) for i in range(d.ncon) if gid in (d.contact[i].geom1, d.contact[i].geom2)]


def test_rear_tyre_feels_the_floor_mu_and_front_grips() -> None:
    plant = Plant(floor=UniformFloor(0.17))
    plant.reset()
    assert _tire_contact_mu(plant, "rear_tire") == [pytest.approx(0.17)]
    assert _tire_contact_mu(plant, "front_tire") == [pytest.approx(3.0)]


@pytest.mark.parametrize("tile", [(1, 1), (2, 6), (5, 0), (3, 3)])
def test_tile_under_rear_tyre_sets_its_friction(tile: tuple[int, int]) -> None:
    floor = TileFloor(extent_m=2.0, seed=11)
    plant = Plant(floor=floor)
    i, j = tile
    centre_x = floor.origin_m + (i + 0.5) * floor.tile_m
    centre_y = floor.origin_m + (j + 0.5) * floor.tile_m
    # Paper world Y = -MuJoCo y; put the rear contact at the tile's centre.
    truth = plant.set_state(np.zeros(5), np.zeros(2), position_m=(centre_x, -centre_y), heading_rad=0.3)
    expected = float(floor.mu_grid[i, j])
    assert truth.mu_rear == pytest.approx(expected)
    assert _tire_contact_mu(plant, "rear_tire") == [pytest.approx(expected)]
    assert _tire_contact_mu(plant, "front_tire") == [pytest.approx(3.0)]


def test_tile_draw_is_seeded_and_bounded() -> None:
    a, b = TileFloor(seed=5, mu_min=0.2, mu_max=0.4), TileFloor(seed=5, mu_min=0.2, mu_max=0.4)
    np.testing.assert_array_equal(a.mu_grid, b.mu_grid)
    assert a.mu_grid.min() >= 0.2 and a.mu_grid.max() <= 0.4
    assert not np.array_equal(a.mu_grid, TileFloor(seed=6, mu_min=0.2, mu_max=0.4).mu_grid)
    assert a.tiles_per_side * a.tile_m >= 2 * a.extent_m
    with pytest.raises(ValueError):
        a.mu_at(1e3, 0.0)


def test_patch_floor_changes_across_the_line() -> None:
    floor = PatchFloor(0.3, 0.1, line_x_m=1.0, extent_m=4.0)
    assert floor.mu_at(0.99, 0.0) == 0.3 and floor.mu_at(1.0, 2.0) == 0.1
    plant = Plant(floor=floor)
    plant.set_state(np.zeros(5), np.zeros(2), position_m=(2.0, 0.0))
    assert _tire_contact_mu(plant, "rear_tire") == [pytest.approx(0.1)]
    plant.set_state(np.zeros(5), np.zeros(2), position_m=(0.0, 0.0))
    assert _tire_contact_mu(plant, "rear_tire") == [pytest.approx(0.3)]


def test_caster_and_trail_follow_params() -> None:
    measured = measure_table_one(build_model(VehicleParams(caster_deg=30.0, trail_m=0.05)))
    assert measured["caster_deg"] == pytest.approx(30.0, rel=1e-6)
    assert measured["trail_m"] == pytest.approx(0.05, rel=1e-6)
    assert math.isfinite(measured["iyy_kg_m2"])
