"""The compiled MJCF: names, Table I figures, friction arrangement, every scene steps cleanly."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from sim_bridge import PatchFloor, SimOptions, TileFloor, UniformFloor, build_model, measure_table_one
from sim_bridge.errors import SimConfigError
from sim_bridge.plant.mujoco_plant import Plant
from sttw_stack.core.msgs import MotorCommand
from sttw_stack.core.params import VehicleParams

TABLE_ONE_KEYS = [
    "mass_kg",
    "com_to_rear_contact_m",
    "com_height_m",
    "ixx_kg_m2",
    "izz_kg_m2",
    "front_wheel_inertia_kg_m2",
    "rear_wheel_inertia_kg_m2",
    "wheel_radius_m",
    "wheelbase_m",
    "trail_m",
    "caster_deg",
]


@pytest.mark.parametrize(
    "params",
    [
        VehicleParams(),
        VehicleParams(mass_kg=6.0, com_height_m=0.22, wheelbase_m=0.45, caster_deg=20.0, ixx_kg_m2=0.04),
    ],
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


def _tire_contacts(plant: Plant, geom_name: str) -> list:
    m, d = plant.model, plant.data
    gid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, geom_name)
    return [d.contact[i] for i in range(d.ncon) if gid in (d.contact[i].geom1, d.contact[i].geom2)]


def test_rear_contact_is_normal_only_and_front_grips() -> None:
    plant = Plant(floor=UniformFloor(0.17))
    plant.reset()
    (rear,) = _tire_contacts(plant, "rear_tire")
    (front,) = _tire_contacts(plant, "front_tire")
    assert rear.dim == 1  # Coulomb rear tyre: MuJoCo only keeps it out of the floor
    assert front.dim == 3 and front.friction[0] == pytest.approx(3.0)


def test_floor_is_one_collision_geom_and_tiles_are_visual_only() -> None:
    floor = TileFloor(extent_m=2.0, seed=1)
    model = build_model(floor=floor)
    colliding = [g for g in range(model.ngeom) if model.geom_contype[g] or model.geom_conaffinity[g]]
    names = {mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) for g in colliding}
    assert names == {"floor", "front_tire", "rear_tire"}
    assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "tile_3_5") >= 0
    assert model.npair == 1


def _sliding_on(plant: Plant, x: float, y: float):
    """Rear wheel spinning at -40 rad/s while rolling at 2 m/s: ~2 m/s longitudinal slip."""
    # Paper world Y = -MuJoCo y; the rear contact at MuJoCo (x, y).
    return plant.set_state(
        np.array([0.0, 0.05, 0.0, 0.2, -20.0]), np.array([0.0, -40.0]), position_m=(x, -y), heading_rad=0.3
    )


def _friction_ratio(truth) -> float:
    return math.hypot(truth.rear_friction_x_n, truth.rear_friction_y_n) / truth.rear_normal_n


@pytest.mark.parametrize("tile", [(1, 1), (2, 6), (5, 0), (3, 3)])
def test_tile_under_rear_tyre_sets_its_friction(tile: tuple[int, int]) -> None:
    """While sliding, |f_r| = mu N_r with the mu of the tile under the rear contact.

    The Coulomb force of a physics step uses N_r of the step before (documented lag), so
    the exact identity is |f_k| = mu N_{k-1}; at a reset N is made consistent (k = 0).
    """
    floor = TileFloor(extent_m=2.0, seed=11)
    plant = Plant(floor=floor, control_period_s=0.001)
    i, j = tile
    centre = (floor.origin_m + (i + 0.5) * floor.tile_m, floor.origin_m + (j + 0.5) * floor.tile_m)
    expected = float(floor.mu_grid[i, j])
    previous = _sliding_on(plant, *centre)
    # Regularisation |s| / sqrt(|s|^2 + eps^2) at ~2 m/s slip: 3e-6 relative.
    assert previous.mu_rear == pytest.approx(expected) and _friction_ratio(previous) == pytest.approx(
        expected, rel=1e-4
    )
    for _ in range(10):  # 10 ms, 2 cm: the same tile
        truth = plant.step(MotorCommand(0, 0.0, -40.0))
        force = math.hypot(truth.rear_friction_x_n, truth.rear_friction_y_n)
        assert truth.mu_rear == pytest.approx(expected)
        assert force / previous.rear_normal_n == pytest.approx(expected, rel=1e-4)
        previous = truth
    assert [c.friction[0] for c in _tire_contacts(plant, "front_tire")] == [pytest.approx(3.0)]


@pytest.mark.parametrize("tile", [(1, 1), (5, 0)])
def test_contact_model_takes_the_tile_mu_too(tile: tuple[int, int]) -> None:
    """``rear_friction="contact"``: the rear pair's mu follows the floor map (one step of lag)."""
    floor = TileFloor(extent_m=2.0, seed=11)
    plant = Plant(floor=floor, control_period_s=0.001, options=SimOptions(rear_friction="contact"))
    i, j = tile
    expected = float(floor.mu_grid[i, j])
    _sliding_on(plant, floor.origin_m + (i + 0.5) * floor.tile_m, floor.origin_m + (j + 0.5) * floor.tile_m)
    ratios = []
    for _ in range(10):
        truth = plant.step(MotorCommand(0, 0.0, -40.0))
        for contact in _tire_contacts(plant, "rear_tire"):
            assert contact.dim == 3 and contact.friction[0] == pytest.approx(expected)
        if truth.rear_normal_n > 1.0:  # this model hops: N_r = 0 on some steps
            ratios.append(_friction_ratio(truth))
    assert ratios and np.allclose(ratios, expected, rtol=1e-2)


def test_patch_floor_changes_across_the_line() -> None:
    floor = PatchFloor(0.3, 0.1, line_x_m=1.0, extent_m=4.0)
    assert floor.mu_at(0.99, 0.0) == 0.3 and floor.mu_at(1.0, 2.0) == 0.1
    plant = Plant(floor=floor)
    for x, mu in [(2.0, 0.1), (0.0, 0.3)]:
        truth = _sliding_on(plant, x, 0.0)
        assert math.hypot(
            truth.rear_friction_x_n, truth.rear_friction_y_n
        ) / truth.rear_normal_n == pytest.approx(mu, rel=1e-3)


def test_set_state_off_the_floor_is_refused() -> None:
    plant = Plant(floor=TileFloor(extent_m=1.0))
    with pytest.raises(SimConfigError, match="position_m"):
        plant.set_state(np.zeros(5), np.zeros(2), position_m=(5.0, 0.0))


def test_tile_draw_is_seeded_and_bounded() -> None:
    a, b = TileFloor(seed=5, mu_min=0.2, mu_max=0.4), TileFloor(seed=5, mu_min=0.2, mu_max=0.4)
    np.testing.assert_array_equal(a.mu_grid, b.mu_grid)
    assert a.mu_grid.min() >= 0.2 and a.mu_grid.max() <= 0.4
    assert not np.array_equal(a.mu_grid, TileFloor(seed=6, mu_min=0.2, mu_max=0.4).mu_grid)
    assert a.tiles_per_side * a.tile_m >= 2 * a.extent_m
    with pytest.raises(ValueError):
        a.mu_at(1e3, 0.0)
    with pytest.raises(SimConfigError, match="mu_max"):
        TileFloor(mu_min=0.3, mu_max=0.2)


def test_caster_and_trail_follow_params() -> None:
    measured = measure_table_one(build_model(VehicleParams(caster_deg=30.0, trail_m=0.05)))
    assert measured["caster_deg"] == pytest.approx(30.0, rel=1e-6)
    assert measured["trail_m"] == pytest.approx(0.05, rel=1e-6)
    assert math.isfinite(measured["iyy_kg_m2"])
