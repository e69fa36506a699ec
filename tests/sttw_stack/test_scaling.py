"""Actuators and MPC tuning derived from the vehicle: Table I gives today's numbers, another robot
gets them scaled (monotone, documented rules), and a configuration can override either."""

from __future__ import annotations

import dataclasses
import math

import pytest

from sttw_stack.app.config import ConfigError, load_config, parse_config
from sttw_stack.control.mpc.controller import SCALED_FIELDS, MPCConfig, scaled_mpc_config
from sttw_stack.core.actuators import (
    TABLE_ONE_ACTUATORS,
    ActuatorError,
    ActuatorLimits,
    actuator_limits_from_mapping,
    derive_actuator_limits,
)
from sttw_stack.core.params import DEFAULT_PARAMS, ParamsError, load_params, shipped_robots

BIG = "large-motorcycle"


def test_table_one_gets_exactly_todays_actuators_and_mpc_tuning():
    # the numbers the MPC was tuned on (docs/virtual_bike.md), bit for bit
    assert derive_actuator_limits(DEFAULT_PARAMS) == ActuatorLimits(
        steer_max_rad=math.radians(45.0),
        steer_rate_max_rad_s=6.0,
        steer_kp_nm_rad=60.0,
        steer_kv_nms_rad=1.0,
        steer_torque_max_nm=10.0,
        rear_wheel_max_rad_s=200.0,
        rear_kv_nms_rad=10.0,
        rear_torque_max_nm=8.0,
    )
    assert scaled_mpc_config(DEFAULT_PARAMS) == MPCConfig()
    assert MPCConfig().dt_s == 0.02 and MPCConfig().horizon == 30
    assert MPCConfig().q_diag == (10.0, 200.0, 1.0, 50.0, 0.1) and MPCConfig().r_diag == (0.1, 0.05)
    assert MPCConfig().s_diag == (0.5, 0.2)  # not the paper's: the input-change term (docs/mpc.md)
    config = load_config("steady-drift")
    assert config.controller_mpc == MPCConfig() and config.actuator_limits == TABLE_ONE_ACTUATORS


def test_the_shipped_large_motorcycle_is_complete_and_loads_by_name():
    assert BIG in shipped_robots()
    big = load_params(BIG)
    assert (big.mass_kg, big.wheelbase_m, big.wheel_radius_m, big.com_height_m) == (12.0, 0.60, 0.14, 0.28)
    # every parameter is in the file (none left at a Table I default by omission)
    import tomllib
    from importlib import resources

    text = resources.files("sttw_stack").joinpath("robots", f"{BIG}.toml").read_text()
    assert set(tomllib.loads(text)["vehicle"]) == set(DEFAULT_PARAMS.as_dict())
    # inertias: Table I's scaled by mass x length^2 (the file's comments), to the 4 digits given
    k_m, k_h, k_b, k_r = 12 / 5.435, 0.28 / 0.195, 0.60 / 0.402, 1.4
    assert big.ixx_kg_m2 == pytest.approx(DEFAULT_PARAMS.ixx_kg_m2 * k_m * k_h**2, rel=1e-3)
    assert big.izz_kg_m2 == pytest.approx(DEFAULT_PARAMS.izz_kg_m2 * k_m * k_b**2, rel=1e-3)
    assert big.front_wheel_inertia_kg_m2 == pytest.approx(
        DEFAULT_PARAMS.front_wheel_inertia_kg_m2 * k_m * k_r**2, rel=1e-3
    )
    with pytest.raises(ParamsError, match="no such parameter file or shipped robot"):
        load_params("small-motorcycle")


def test_a_heavier_robot_gets_a_servo_sized_for_its_fork():
    big = load_params(BIG)
    lim = derive_actuator_limits(big)
    ref = TABLE_ONE_ACTUATORS
    scale = big.front_wheel_inertia_kg_m2 / DEFAULT_PARAMS.front_wheel_inertia_kg_m2  # J / J_ref
    # same natural frequency sqrt(kp / J) and damping ratio kv / (2 sqrt(kp J)) as the paper's servo
    assert lim.steer_kp_nm_rad / scale == pytest.approx(ref.steer_kp_nm_rad, rel=1e-12)
    assert lim.steer_kv_nms_rad / math.sqrt(lim.steer_kp_nm_rad * scale) == pytest.approx(
        ref.steer_kv_nms_rad / math.sqrt(ref.steer_kp_nm_rad), rel=1e-12
    )
    # rear torque from weight x mu x r; rates slower by sqrt(h / g); the angle limit is geometry
    load = big.friction_coefficient * big.mass_kg * big.gravity_m_s2 * big.wheel_radius_m
    assert lim.rear_torque_max_nm / load == pytest.approx(ref.rear_torque_max_nm / 1.5995205, rel=1e-6)
    s = big.time_scale_s / DEFAULT_PARAMS.time_scale_s
    assert lim.steer_rate_max_rad_s == pytest.approx(6.0 / s) and lim.rear_wheel_max_rad_s == pytest.approx(
        200.0 / s
    )
    assert lim.steer_max_rad == ref.steer_max_rad


@pytest.mark.parametrize(
    "field, key, grows",
    [
        ("front_wheel_inertia_kg_m2", "steer_kp_nm_rad", True),
        ("front_wheel_inertia_kg_m2", "steer_torque_max_nm", True),
        ("mass_kg", "rear_torque_max_nm", True),
        ("friction_coefficient", "rear_torque_max_nm", True),
        ("rear_wheel_inertia_kg_m2", "rear_kv_nms_rad", True),
        ("com_height_m", "steer_rate_max_rad_s", False),
        ("com_height_m", "rear_wheel_max_rad_s", False),
    ],
)
def test_actuator_derivation_is_monotone(field, key, grows):
    values = [
        getattr(
            derive_actuator_limits(DEFAULT_PARAMS.replace(**{field: getattr(DEFAULT_PARAMS, field) * k})), key
        )
        for k in (0.8, 1.0, 1.25)
    ]
    assert (values == sorted(values)) if grows else (values == sorted(values, reverse=True))
    assert values[0] != values[2]


def test_mpc_scaling_follows_the_capsize_time_scale():
    big = load_params(BIG)
    s = big.time_scale_s / DEFAULT_PARAMS.time_scale_s
    cfg, ref = scaled_mpc_config(big), MPCConfig()
    assert 1.15 < s < 1.25
    assert cfg.horizon == ref.horizon and cfg.dt_s == pytest.approx(round(ref.dt_s * s, 3), abs=1e-12)
    # angles keep their weights and bounds; rates (roll rate, yaw rate, wheel spins, steer rate) scale
    assert cfg.q_diag[:2] == ref.q_diag[:2] and cfg.x_max[:2] == ref.x_max[:2]
    assert cfg.q_diag[2:] == pytest.approx([q * s * s for q in ref.q_diag[2:]])
    # the steer rate's weight also grows with the fork's inertia (its kinetic energy)
    fork = big.front_wheel_inertia_kg_m2 / DEFAULT_PARAMS.front_wheel_inertia_kg_m2
    assert cfg.r_diag == pytest.approx([ref.r_diag[0] * s * s * fork, ref.r_diag[1] * s * s])
    # the penalty on the input's change scales as R (the same inputs)
    assert cfg.s_diag == pytest.approx([ref.s_diag[0] * s * s * fork, ref.s_diag[1] * s * s])
    assert cfg.u_max == pytest.approx([u / s for u in ref.u_max]) and cfg.x_min[3] == pytest.approx(
        ref.x_min[3] / s
    )
    # a taller robot is slower: longer interval, never shorter; a heavier fork is swung less eagerly
    taller = scaled_mpc_config(DEFAULT_PARAMS.replace(com_height_m=0.4))
    assert taller.dt_s > cfg.dt_s > ref.dt_s
    heavier_fork = scaled_mpc_config(DEFAULT_PARAMS.replace(front_wheel_inertia_kg_m2=0.03))
    assert heavier_fork.r_diag[0] > ref.r_diag[0] and heavier_fork.dt_s == ref.dt_s
    # only the documented fields change
    assert {
        f.name for f in dataclasses.fields(MPCConfig) if getattr(cfg, f.name) != getattr(ref, f.name)
    } <= set(SCALED_FIELDS)


def test_configuration_scales_what_it_does_not_give_and_keeps_what_it_gives():
    big = load_params(BIG)
    # --params on a shipped scenario: the MPC follows the new vehicle
    config = load_config("steady-drift").replace(vehicle=big)
    assert config.controller_mpc == dataclasses.replace(scaled_mpc_config(big), horizon=30)
    assert config.actuator_limits == derive_actuator_limits(big)
    # an explicit key is the user's and survives a change of vehicle
    doc = {"controller": {"dt_s": 0.01, "q_diag": [1, 2, 3, 4, 5]}, "actuators": {"steer_kp_nm_rad": 300.0}}
    mine = parse_config(doc).replace(vehicle=big)
    assert mine.controller_mpc.dt_s == 0.01 and mine.controller_mpc.q_diag == (1, 2, 3, 4, 5)
    assert mine.controller_mpc.r_diag == scaled_mpc_config(big).r_diag
    assert mine.actuator_limits.steer_kp_nm_rad == 300.0
    assert mine.actuator_limits.steer_kv_nms_rad == derive_actuator_limits(big).steer_kv_nms_rad
    # the document round-trips (a log rebuilds the same run)
    assert parse_config(mine.to_document()) == mine


@pytest.mark.parametrize(
    "table, message",
    [
        ({"steer_kp": 1.0}, "[actuators] steer_kp: unknown actuator key"),
        ({"steer_kp_nm_rad": -5}, "[actuators] steer_kp_nm_rad: expected a positive finite number, got -5"),
        ({"rear_torque_max_nm": "lots"}, "[actuators] rear_torque_max_nm: expected a positive finite number"),
        ({"steer_max_rad": 1.5}, "[actuators] steer_max_rad: expected below 80 deg"),
    ],
)
def test_bad_actuator_tables_are_one_line_errors(table, message):
    with pytest.raises(ConfigError) as err:
        parse_config({"actuators": table}, "mine.toml")
    assert str(err.value).startswith(f"mine.toml: {message}") and "\n" not in str(err.value)
    with pytest.raises(ActuatorError):
        actuator_limits_from_mapping(DEFAULT_PARAMS, table)
