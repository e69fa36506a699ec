"""Friction floors for the virtual bike.

A floor is three things: one MJCF collision geom (named ``floor``) that carries the robot,
visual-only geoms that show the friction pattern, and a function ``mu_at(x_m, y_m)`` that
says which Coulomb coefficient lies under a point. The rear tyre's friction is *not* a
MuJoCo contact property: the plant applies Coulomb friction itself every physics step with
``mu_at`` at the rear contact point (see :mod:`sim_bridge.plant.mujoco_plant`), so a tile floor needs
no collision geom, contact pair or solver row per tile -- its cost does not grow with the
tile count. The front tyre rolls on MuJoCo's native contact with its own high mu.

Coordinates: ``mu_at`` takes *MuJoCo world* coordinates (x forward at qpos0, y left,
metres), because floors are MuJoCo objects; the plant converts its paper-frame truth.

A floor that changes *in time* (:class:`TimedFloor`: a friction step at a given time of the
plant's clock: "mu steps from 0.30 to 0.20 at 2 s", ``[io] floor = "step"``) is a sequence of such
floors; the plant swaps the active one at the physics step where its start time falls, so
the tyre, the truth and the IMU always read one static floor.

Every floor's top surface is the plane z = 0, and every floor collides as one infinite
plane (class ``floor``; the visual geoms use ``floor_visual``, both defined by
:func:`sim_bridge.plant.mjcf.scene_xml`). A box for a finite floor would let the robot fall off
its edge, but MuJoCo's ellipsoid-box collision (general convex) is ~30 % slower per step
than its analytic ellipsoid-plane one. Beyond a finite floor's edge ``mu_at`` raises
OffFloorError; the plant then keeps the coefficient of the last point on the floor (the
edge tiles extend outward) and reports ``mu_rear = nan`` so that callers see it. A finite
floor's plane is transparent so the visual tiles, also at z = 0, render without z-fighting.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from sim_bridge.errors import SimConfigError

#: Priority given to the floor geom (the rear tyre has 0, the front tyre more than this).
FLOOR_PRIORITY = 1
#: Half thickness of the box geoms that make finite floors, tiles and patches (top at z = 0).
_SLAB_HALF_THICKNESS_M = 0.05


class OffFloorError(ValueError):
    """``mu_at`` was asked about a point where the floor has no surface."""


@runtime_checkable
class Floor(Protocol):
    """What the MJCF builder and the plant need from a floor."""

    def mu_at(self, x_m: float, y_m: float) -> float:
        """Coulomb friction coefficient at MuJoCo world point (x, y); OffFloorError off the floor."""
        ...

    def collision_xml(self) -> str:
        """The one MJCF collision ``<geom name="floor" class="floor" .../>`` (world body)."""
        ...

    def visual_xml(self) -> str:
        """Visual-only MJCF geoms (class ``floor_visual``) showing the friction pattern; may be empty."""
        ...


def _check_mu(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value) or value <= 0.0 or value > 2.0:
        raise SimConfigError(f"{name}: expected a friction coefficient in (0, 2], got {value!r}")
    return value


def _box_xml(
    name: str, cls: str, center_x: float, center_y: float, half_x: float, half_y: float, rgba: str
) -> str:
    return (
        f'<geom name="{name}" class="{cls}" type="box" '
        f'pos="{center_x:.9g} {center_y:.9g} {-_SLAB_HALF_THICKNESS_M}" '
        f'size="{half_x:.9g} {half_y:.9g} {_SLAB_HALF_THICKNESS_M}" rgba="{rgba}"/>'
    )


def _plane_xml(visible: bool) -> str:
    """The one collision geom: an infinite plane (transparent when visual geoms draw the floor)."""
    look = 'material="floor_grid"' if visible else 'rgba="0 0 0 0"'
    return f'<geom name="floor" class="floor" type="plane" size="0 0 0.05" {look}/>'


def _grey(mu: float, lo: float, hi: float) -> str:
    """A grey level for rendering: darker means more friction."""
    t = 0.5 if hi <= lo else (mu - lo) / (hi - lo)
    level = 0.75 - 0.35 * min(max(t, 0.0), 1.0)
    return f"{level:.3f} {level:.3f} {level + 0.03:.3f} 1"


@dataclass(frozen=True)
class UniformFloor:
    """One infinite plane with a single friction coefficient ``mu``."""

    mu: float = 0.3

    def __post_init__(self) -> None:
        object.__setattr__(self, "mu", _check_mu("mu", self.mu))

    def mu_at(self, x_m: float, y_m: float) -> float:
        return self.mu

    def collision_xml(self) -> str:
        return _plane_xml(visible=True)

    def visual_xml(self) -> str:
        return ""


@dataclass(frozen=True)
class TileFloor:
    """The paper's variable-friction ground: square tiles, mu drawn uniformly per tile.

    Tiles cover the square [-extent_m, extent_m]^2 (rounded out to whole tiles); tile
    (i, j) spans x in [x0 + i*tile_m, x0 + (i+1)*tile_m) and likewise in y, with
    x0 = y0 = -n*tile_m/2. Outside the covered square ``mu_at`` raises OffFloorError
    (see the module docstring for what the plant does there).

    Attributes:
        tile_m: edge length of a tile (the paper: 0.5 m).
        mu_min, mu_max: bounds of the uniform draw (the paper: 0.25, 0.35).
        seed: seed of the draw (numpy's default_rng); same seed, same floor.
        extent_m: half width of the covered square. Drift circles have radii of about
            1 to 5 m at the paper's operating points, so the default 8 m covers them from
            a start at the origin. The physics cost does not depend on it (one collision
            plane; mu is looked up per step); only the visual model's geom count grows.
    """

    tile_m: float = 0.5
    mu_min: float = 0.25
    mu_max: float = 0.35
    seed: int = 0
    extent_m: float = 8.0
    _mu: np.ndarray = field(init=False, repr=False, compare=False)
    _rows: tuple[tuple[float, ...], ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.tile_m) and self.tile_m > 0.0):
            raise SimConfigError(f"tile_m: expected a positive length, got {self.tile_m!r}")
        if not (math.isfinite(self.extent_m) and self.extent_m > 0.0):
            raise SimConfigError(f"extent_m: expected a positive length, got {self.extent_m!r}")
        lo = _check_mu("mu_min", self.mu_min)
        hi = _check_mu("mu_max", self.mu_max)
        if hi < lo:
            raise SimConfigError(f"mu_max: expected a value >= mu_min = {lo}, got {hi}")
        n = int(math.ceil(2.0 * self.extent_m / self.tile_m - 1e-9))
        rng = np.random.default_rng(self.seed)
        mu = rng.uniform(lo, hi, size=(n, n))  # indexed [i (x), j (y)]
        mu.setflags(write=False)
        object.__setattr__(self, "_mu", mu)
        # Plain nested tuples: mu_at runs every physics step, and indexing Python floats
        # is several times faster than indexing a numpy array element by element.
        object.__setattr__(self, "_rows", tuple(tuple(float(v) for v in row) for row in mu))

    @property
    def tiles_per_side(self) -> int:
        return self._mu.shape[0]

    @property
    def mu_grid(self) -> np.ndarray:
        """The drawn coefficients, read-only, indexed [i along x, j along y]."""
        return self._mu

    @property
    def origin_m(self) -> float:
        """World x (and y) of the lower edge of tile 0."""
        return -0.5 * self.tiles_per_side * self.tile_m

    def tile_index(self, x_m: float, y_m: float) -> tuple[int, int]:
        """(i, j) of the tile containing the point; OffFloorError off the tiled square."""
        x0 = -0.5 * len(self._rows) * self.tile_m
        i = math.floor((x_m - x0) / self.tile_m)
        j = math.floor((y_m - x0) / self.tile_m)
        n = len(self._rows)
        if not (0 <= i < n and 0 <= j < n):
            raise OffFloorError(f"point ({x_m:.3f}, {y_m:.3f}) m is off the tiled floor (half width {-x0} m)")
        return i, j

    def mu_at(self, x_m: float, y_m: float) -> float:
        i, j = self.tile_index(x_m, y_m)
        return self._rows[i][j]

    def collision_xml(self) -> str:
        return _plane_xml(visible=False)

    def visual_xml(self) -> str:
        half = 0.5 * self.tile_m
        x0 = self.origin_m
        lines = []
        for i in range(self.tiles_per_side):
            for j in range(self.tiles_per_side):
                mu = float(self._mu[i, j])
                lines.append(
                    _box_xml(
                        f"tile_{i}_{j}",
                        "floor_visual",
                        x0 + (i + 0.5) * self.tile_m,
                        x0 + (j + 0.5) * self.tile_m,
                        half,
                        half,
                        _grey(mu, self.mu_min, self.mu_max),
                    )
                )
        return "\n".join(lines)


@dataclass(frozen=True)
class PatchFloor:
    """Two friction regions split by the line x = line_x_m (MuJoCo world x).

    ``mu_before`` for x < line_x_m, ``mu_after`` for x >= line_x_m; the floor is the square
    extending ``extent_m`` from the origin in every direction (OffFloorError beyond it).
    """

    mu_before: float = 0.3
    mu_after: float = 0.2
    line_x_m: float = 2.0
    extent_m: float = 15.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "mu_before", _check_mu("mu_before", self.mu_before))
        object.__setattr__(self, "mu_after", _check_mu("mu_after", self.mu_after))
        if not (math.isfinite(self.extent_m) and self.extent_m > abs(self.line_x_m)):
            raise SimConfigError(
                f"extent_m: expected a half width beyond |line_x_m| = {abs(self.line_x_m)}, got "
                f"{self.extent_m!r}"
            )

    def mu_at(self, x_m: float, y_m: float) -> float:
        e = self.extent_m
        if not (-e <= x_m <= e and -e <= y_m <= e):
            raise OffFloorError(f"point ({x_m:.3f}, {y_m:.3f}) m is off the patch floor (half width {e} m)")
        return self.mu_before if x_m < self.line_x_m else self.mu_after

    def collision_xml(self) -> str:
        return _plane_xml(visible=False)

    def visual_xml(self) -> str:
        e, line = self.extent_m, self.line_x_m
        lo, hi = sorted((self.mu_before, self.mu_after))
        before_half = 0.5 * (line + e)
        after_half = 0.5 * (e - line)
        return "\n".join(
            [
                _box_xml(
                    "patch_before",
                    "floor_visual",
                    -e + before_half,
                    0.0,
                    before_half,
                    e,
                    _grey(self.mu_before, lo, hi),
                ),
                _box_xml(
                    "patch_after",
                    "floor_visual",
                    line + after_half,
                    0.0,
                    after_half,
                    e,
                    _grey(self.mu_after, lo, hi),
                ),
            ]
        )


@dataclass(frozen=True)
class TimedFloor:
    """Floors in sequence on the plant's clock: ``first`` from t = 0, then each of ``changes``.

    ``changes`` is ((start_s, floor), ...) with strictly increasing, positive start times
    (seconds of the plant's clock, the time the truth and the virtual bike's faults carry;
    it restarts at every placement of the robot). :class:`~sim_bridge.plant.mujoco_plant.Plant` swaps
    the active floor at the first physics step that starts at or after a change's time, so
    the change is exact to the physics step (1 ms). All floors collide as the same infinite
    plane (every floor here does), so the compiled model does not change; the MJCF and the
    pictures show ``first``.

    The Floor protocol's methods describe ``first`` (the floor at t = 0); ask
    :meth:`floor_at` for another time.
    """

    first: Floor
    changes: tuple[tuple[float, Floor], ...]

    def __post_init__(self) -> None:
        changes = tuple((float(t), f) for t, f in self.changes)
        if not changes:
            raise SimConfigError("changes: expected at least one (start_s, floor) change")
        times = [t for t, _ in changes]
        if not all(math.isfinite(t) and t > 0.0 for t in times) or any(
            b <= a for a, b in zip(times, times[1:])
        ):
            raise SimConfigError(
                f"changes: expected positive, strictly increasing start times (s), got {times}"
            )
        object.__setattr__(self, "changes", changes)

    @classmethod
    def step(cls, mu_before: float, mu_after: float, step_at_s: float) -> TimedFloor:
        """A uniform floor whose mu steps from ``mu_before`` to ``mu_after`` at ``step_at_s``."""
        if not (math.isfinite(step_at_s) and step_at_s > 0.0):
            raise SimConfigError(f"mu_step_at_s: expected a positive time (s), got {step_at_s!r}")
        before, after = _check_mu("mu_before", mu_before), _check_mu("mu_after", mu_after)
        return cls(UniformFloor(before), ((step_at_s, UniformFloor(after)),))

    def change_times_ns(self) -> tuple[int, ...]:
        """The changes' start times in integer ns (the plant's clock)."""
        return tuple(int(round(t * 1e9)) for t, _ in self.changes)

    def floor_at(self, t_ns: int) -> Floor:
        """The floor active at plant time ``t_ns`` (a change applies from its start time on)."""
        active = self.first
        for start_ns, (_, floor) in zip(self.change_times_ns(), self.changes):
            if t_ns < start_ns:
                break
            active = floor
        return active

    def mu_at(self, x_m: float, y_m: float) -> float:
        return self.first.mu_at(x_m, y_m)

    def collision_xml(self) -> str:
        return self.first.collision_xml()

    def visual_xml(self) -> str:
        return self.first.visual_xml()
