"""VehicleParams: Table I defaults, TOML loading and the refusals a user relies on."""

import math

import pytest

from sttw_stack.core.params import ParamsError, VehicleParams, load_params


def test_defaults_are_table_one():
    p = VehicleParams()
    assert (p.mass_kg, p.ixx_kg_m2, p.izz_kg_m2) == (5.435, 3.31e-2, 9.40e-2)
    assert (p.front_wheel_inertia_kg_m2, p.rear_wheel_inertia_kg_m2) == (2.03e-2, 2.17e-2)
    assert (p.friction_coefficient, p.com_to_rear_contact_m, p.wheelbase_m) == (0.3, 0.164, 0.402)
    assert (p.trail_m, p.com_height_m, p.wheel_radius_m, p.caster_deg, p.gravity_m_s2) == (
        0.023,
        0.195,
        0.100,
        25.0,
        9.81,
    )
    assert p.caster_rad == pytest.approx(math.radians(25.0))


def test_toml_subset_overrides_defaults(tmp_path):
    f = tmp_path / "bike.toml"
    f.write_text("[vehicle]\nmass_kg = 6.5\nfriction_coefficient = 0.35\ncaster_deg = 20\n")
    p = load_params(f)
    assert p.mass_kg == 6.5 and p.friction_coefficient == 0.35 and p.caster_deg == 20.0
    assert p.wheelbase_m == VehicleParams().wheelbase_m
    assert load_params(None) == VehicleParams()
    assert VehicleParams().front_gyro_factor == 0.0  # the paper's model by default
    assert VehicleParams(front_gyro_factor=1.0).front_gyro_factor == 1.0


@pytest.mark.parametrize(
    "body, key",
    [
        ("mass = 6.0", "mass"),  # unknown key
        ('mass_kg = "heavy"', "mass_kg"),  # not a number
        ("mass_kg = true", "mass_kg"),
        ("wheelbase_m = 0.0", "wheelbase_m"),  # non-positive
        ("friction_coefficient = -0.3", "friction_coefficient"),
        ("com_to_rear_contact_m = 0.5", "com_to_rear_contact_m"),  # a >= b
        ("caster_deg = 95", "caster_deg"),
        ("trail_m = 0.5", "trail_m"),  # trail longer than the wheelbase
        ("com_height_m = nan", "com_height_m"),
        ("front_gyro_factor = 1.5", "front_gyro_factor"),
        ("front_gyro_factor = -0.1", "front_gyro_factor"),
    ],
)
def test_refusals_name_the_key(tmp_path, body, key):
    f = tmp_path / "bad.toml"
    f.write_text(f"[vehicle]\n{body}\n")
    with pytest.raises(ParamsError) as err:
        load_params(f)
    assert key in str(err.value)
    assert "\n" not in str(err.value)


def test_missing_file_and_bad_toml_and_unknown_table(tmp_path):
    with pytest.raises(ParamsError, match="not found"):
        load_params(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[vehicle\nmass_kg = 1\n")
    with pytest.raises(ParamsError, match="not valid TOML"):
        load_params(bad)
    other = tmp_path / "other.toml"
    other.write_text("[vehicel]\nmass_kg = 1\n")
    with pytest.raises(ParamsError, match="vehicel"):
        load_params(other)
