"""Vehicle parameters: the paper's Table I, and loading/validation from TOML.

All values are SI (kg, m, kg m^2, m/s^2) except ``caster_deg``, which keeps the unit
in its name because that is how datasheets and the paper state it; code reads the
radian value through :attr:`VehicleParams.caster_rad`.

A TOML file overrides any subset of the defaults from its ``[vehicle]`` table::

    [vehicle]
    mass_kg = 6.0
    friction_coefficient = 0.35

Unknown keys, non-numbers, non-positive values and physically inconsistent sets
(for example a COM that is not between the two contact points) raise
:class:`ParamsError`, whose message names the offending key.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from sttw_stack.core.errors import UserError
from sttw_stack.core.fileio import read_toml

#: Model options among the parameters that may be zero (fractions in [0, 1]).
_FRACTIONS = frozenset({"front_gyro_factor", "trail_geometry_factor"})


class ParamsError(UserError):
    """A parameter set or parameter file was refused; the message names the key or file."""


@dataclass(frozen=True)
class VehicleParams:
    """Physical parameters of an STTW robot (defaults: the paper's Table I).

    Attributes:
        mass_kg: total mass m.
        ixx_kg_m2: roll inertia Ic_xx of the whole robot about its COM.
        izz_kg_m2: yaw inertia Ic_zz of the whole robot about its COM.
        front_wheel_inertia_kg_m2: spin inertia I_f of the front wheel about its axle.
        rear_wheel_inertia_kg_m2: spin inertia I_r of the rear wheel about its axle.
        friction_coefficient: Coulomb friction coefficient mu of the rear tyre.
        com_to_rear_contact_m: horizontal distance a from the rear contact to the COM.
        wheelbase_m: horizontal distance b between the two contact points.
        trail_m: trail length c.
        com_height_m: COM height h above the ground (upright).
        wheel_radius_m: radius r of both wheels.
        caster_deg: caster angle lambda, in degrees.
        gravity_m_s2: gravitational acceleration g.
        front_gyro_factor: how much of the front wheel's gyroscopic roll moment
            I_f omega_f psidot cos(delta_f) cos(phi) the model includes: 0 (default) is the
            paper's model, which has only the rear wheel's; 1 is the physics of a real front
            wheel. Dimensionless, in [0, 1]. Not a Table I figure: the MuJoCo bike has the
            real moment whatever this says (docs/virtual_bike.md measures the difference).
        trail_geometry_factor: 0 (default) puts the front contact at (b, 0) whatever the
            steer, as the paper does; 1 takes the fork's exact geometry: the contact trails
            the steering axis' ground point by c along the wheel heading (b + c (1 - cos
            delta_f), -c sin delta_f) and moves further with the lean and the frame's
            pitch, and the heading and the COM's arms follow (docs/drift_model.md).
            Dimensionless, in [0, 1].
    """

    mass_kg: float = 5.435
    ixx_kg_m2: float = 3.31e-2
    izz_kg_m2: float = 9.40e-2
    front_wheel_inertia_kg_m2: float = 2.03e-2
    rear_wheel_inertia_kg_m2: float = 2.17e-2
    friction_coefficient: float = 0.3
    com_to_rear_contact_m: float = 0.164
    wheelbase_m: float = 0.402
    trail_m: float = 0.023
    com_height_m: float = 0.195
    wheel_radius_m: float = 0.100
    caster_deg: float = 25.0
    gravity_m_s2: float = 9.81
    front_gyro_factor: float = 0.0
    trail_geometry_factor: float = 0.0

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            # bool is an int subclass; a flag is never a physical quantity.
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ParamsError(f"{f.name}: expected a number, got {value!r}")
            if not math.isfinite(value):
                raise ParamsError(f"{f.name}: expected a finite number, got {value!r}")
            if f.name in _FRACTIONS:
                if not 0.0 <= value <= 1.0:
                    raise ParamsError(f"{f.name}: expected a fraction in [0, 1], got {value!r}")
            elif value <= 0.0:
                raise ParamsError(f"{f.name}: expected a positive value, got {value!r}")
            object.__setattr__(self, f.name, float(value))
        if self.com_to_rear_contact_m >= self.wheelbase_m:
            raise ParamsError(
                f"com_to_rear_contact_m: the COM must lie between the contact points "
                f"(expected < wheelbase_m = {self.wheelbase_m}), got {self.com_to_rear_contact_m}"
            )
        if self.caster_deg >= 90.0:
            raise ParamsError(f"caster_deg: expected an angle below 90 deg, got {self.caster_deg}")
        if self.trail_m >= self.wheelbase_m:
            raise ParamsError(
                f"trail_m: expected a trail shorter than wheelbase_m = {self.wheelbase_m}, got {self.trail_m}"
            )
        if self.friction_coefficient > 2.0:
            raise ParamsError(
                "friction_coefficient: expected a tyre-floor coefficient in (0, 2], got "
                f"{self.friction_coefficient}"
            )

    @property
    def caster_rad(self) -> float:
        """Caster angle lambda in radians."""
        return math.radians(self.caster_deg)

    @property
    def time_scale_s(self) -> float:
        """tau = sqrt(h / g) (s): the time scale of the capsize (inverted-pendulum) mode.

        Actuator rate limits and the MPC's interval and weights scale with it
        (:mod:`sttw_stack.core.actuators`, :func:`sttw_stack.control.mpc.controller.scaled_mpc_config`).
        """
        return math.sqrt(self.com_height_m / self.gravity_m_s2)

    def replace(self, **changes: float) -> VehicleParams:
        """A copy with some fields changed (validated like the constructor)."""
        unknown = set(changes) - {f.name for f in fields(self)}
        if unknown:
            raise ParamsError(f"{sorted(unknown)[0]}: unknown vehicle parameter")
        return dataclasses.replace(self, **changes)

    def as_dict(self) -> dict[str, float]:
        """The parameters as a plain ``{key: value}`` dict, keys as in the TOML file."""
        return dataclasses.asdict(self)

    @classmethod
    def from_mapping(cls, table: Mapping[str, Any]) -> VehicleParams:
        """Defaults overridden by ``table`` (the contents of a ``[vehicle]`` table)."""
        known = {f.name for f in fields(cls)}
        for key in table:
            if key not in known:
                raise ParamsError(
                    f"{key}: unknown vehicle parameter (expected one of {', '.join(sorted(known))})"
                )
        return cls(**dict(table))

    @classmethod
    def from_toml(cls, path: str | Path) -> VehicleParams:
        """Load a TOML file whose ``[vehicle]`` table overrides the defaults."""
        path = Path(path)
        document = read_toml(path, "parameter file", ParamsError)
        unknown_tables = set(document) - {"vehicle"}
        if unknown_tables:
            raise ParamsError(
                f"{path}: unknown table or key {sorted(unknown_tables)[0]!r} (expected [vehicle])"
            )
        table = document.get("vehicle", {})
        if not isinstance(table, dict):
            raise ParamsError(f"{path}: 'vehicle' must be a table")
        try:
            return cls.from_mapping(table)
        except ParamsError as exc:
            raise ParamsError(f"{path}: {exc}") from None


#: The paper's Table I, built once (validation is not free on hot paths).
DEFAULT_PARAMS = VehicleParams()

#: The model's variants as overrides of the vehicle parameters (``[controller] model``): the
#: project's extended model (the front wheel's gyroscopic torque and the trail's geometry) and the
#: paper's own equations without them. The MPC, the EKF and the equilibria choose one.
MODEL_VARIANTS: dict[str, dict[str, float]] = {
    "extended": {"front_gyro_factor": 1.0, "trail_geometry_factor": 1.0},
    "paper": {"front_gyro_factor": 0.0, "trail_geometry_factor": 0.0},
}


def shipped_robots() -> list[str]:
    """Names of the vehicle parameter files shipped with the package (``sttw_stack/robots/NAME.toml``)."""
    from importlib import resources

    folder = resources.files("sttw_stack").joinpath("robots")
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))


def load_params(path: str | Path | None) -> VehicleParams:
    """The defaults when ``path`` is None, else the file's values over the defaults.

    ``path`` may also name a robot shipped with the package (:func:`shipped_robots`, e.g.
    ``"large-motorcycle"``); a name ending in ``.toml`` or an existing file is always a path.
    """
    if path is None:
        return DEFAULT_PARAMS
    text = str(path)
    if not text.endswith(".toml") and not Path(text).exists():
        from importlib import resources

        if text not in shipped_robots():
            raise ParamsError(
                f"{text}: no such parameter file or shipped robot (shipped: {', '.join(shipped_robots())})"
            )
        with resources.as_file(resources.files("sttw_stack").joinpath("robots", f"{text}.toml")) as file:
            return VehicleParams.from_toml(file)
    return VehicleParams.from_toml(path)
