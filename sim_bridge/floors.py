"""Friction floors for the virtual bike.

A floor is two things at once: the MJCF geoms that MuJoCo collides the tyres with, and
a function ``mu_at(x_m, y_m)`` that says which Coulomb coefficient lies under a point.
The plant uses the second to report the mu under each tyre in its ground truth, and the
tests use it to prove that MuJoCo's contact really carries that coefficient.

Coordinates: ``mu_at`` takes *MuJoCo world* coordinates (x forward at qpos0, y left,
metres), because floors are MuJoCo objects; the plant converts its paper-frame truth.

Every floor's top surface is the plane z = 0. Floor geoms use the MJCF default class
``floor`` that :func:`sim_bridge.mjcf.scene_xml` defines: priority 1, condim 3 and the
robot's contact solref/solimp. Against the rear tyre (priority 0) MuJoCo then takes the
floor's friction (and solver parameters) for the contact; the front tyre has a higher
priority still and keeps its own grip (see ``mjcf.py``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

#: Priority given to every floor geom (the rear tyre has 0, the front tyre more than this).
FLOOR_PRIORITY = 1
#: Half thickness of the box geoms that make tiles and patches (their top is at z = 0).
_SLAB_HALF_THICKNESS_M = 0.05


@runtime_checkable
class Floor(Protocol):
    """What the MJCF builder and the plant need from a floor."""

    def mu_at(self, x_m: float, y_m: float) -> float:
        """Coulomb friction coefficient of the floor at MuJoCo world point (x, y)."""
        ...

    def geoms_xml(self) -> str:
        """MJCF ``<geom>`` elements (for the world body) that make the floor."""
        ...

    def contact_geoms(self) -> list[tuple[str, float]]:
        """(geom name, mu) of every floor geom, for the rear tyre's explicit contact pairs."""
        ...


def _check_mu(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value) or value <= 0.0 or value > 2.0:
        raise ValueError(f"{name}: expected a friction coefficient in (0, 2], got {value!r}")
    return value


def _slab_xml(name: str, center_x: float, center_y: float, half_x: float, half_y: float, mu: float, rgba: str) -> str:
    # Class "floor" (priority, condim 3) makes this slab's mu the contact's mu against the
    # rear tyre; torsional/rolling entries are unused with condim 3.
    return (
        f'<geom name="{name}" type="box" pos="{center_x:.6g} {center_y:.6g} {-_SLAB_HALF_THICKNESS_M}" '
        f'size="{half_x:.6g} {half_y:.6g} {_SLAB_HALF_THICKNESS_M}" friction="{mu:.9g} 0 0" '
        f'class="floor" rgba="{rgba}"/>'
    )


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

    def contact_geoms(self) -> list[tuple[str, float]]:
        return [("floor", self.mu)]

    def geoms_xml(self) -> str:
        return (
            f'<geom name="floor" type="plane" size="0 0 0.05" material="floor_grid" '
            f'friction="{self.mu:.9g} 0 0" class="floor"/>'
        )


@dataclass(frozen=True)
class TileFloor:
    """The paper's variable-friction ground: square tiles, mu drawn uniformly per tile.

    Tiles cover the square [-extent_m, extent_m]^2 (rounded out to whole tiles); tile
    (i, j) spans x in [x0 + i*tile_m, x0 + (i+1)*tile_m) and likewise in y, with
    x0 = y0 = -n*tile_m/2. Outside the covered square ``mu_at`` raises, since there is
    no floor there (the robot would fall off the edge).

    Attributes:
        tile_m: edge length of a tile (the paper: 0.5 m).
        mu_min, mu_max: bounds of the uniform draw (the paper: 0.25, 0.35).
        seed: seed of the draw (numpy's default_rng); same seed, same floor.
        extent_m: half width of the covered square. Drift circles have radii of about
            1 to 5 m at the paper's operating points, so the default 8 m covers them from
            a start at the origin. Cost grows with the tile count: the rear tyre meets
            the floor through one explicit contact pair per tile (see ``mjcf.py``), about
            30 us per physics step at 8 m (1024 tiles), against ~6 us on a uniform plane.
    """

    tile_m: float = 0.5
    mu_min: float = 0.25
    mu_max: float = 0.35
    seed: int = 0
    extent_m: float = 8.0
    _mu: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.tile_m) and self.tile_m > 0.0):
            raise ValueError(f"tile_m: expected a positive length, got {self.tile_m!r}")
        if not (math.isfinite(self.extent_m) and self.extent_m > 0.0):
            raise ValueError(f"extent_m: expected a positive length, got {self.extent_m!r}")
        lo = _check_mu("mu_min", self.mu_min)
        hi = _check_mu("mu_max", self.mu_max)
        if hi < lo:
            raise ValueError(f"mu_max: expected a value >= mu_min = {lo}, got {hi}")
        n = int(math.ceil(2.0 * self.extent_m / self.tile_m - 1e-9))
        rng = np.random.default_rng(self.seed)
        mu = rng.uniform(lo, hi, size=(n, n))  # indexed [i (x), j (y)]
        mu.setflags(write=False)
        object.__setattr__(self, "_mu", mu)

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
        """(i, j) of the tile containing the point; ValueError off the tiled square."""
        i = math.floor((x_m - self.origin_m) / self.tile_m)
        j = math.floor((y_m - self.origin_m) / self.tile_m)
        n = self.tiles_per_side
        if not (0 <= i < n and 0 <= j < n):
            raise ValueError(f"point ({x_m:.3f}, {y_m:.3f}) m is off the tiled floor (half width {-self.origin_m} m)")
        return i, j

    def mu_at(self, x_m: float, y_m: float) -> float:
        i, j = self.tile_index(x_m, y_m)
        return float(self._mu[i, j])

    def contact_geoms(self) -> list[tuple[str, float]]:
        n = self.tiles_per_side
        return [(f"tile_{i}_{j}", float(self._mu[i, j])) for i in range(n) for j in range(n)]

    def geoms_xml(self) -> str:
        half = 0.5 * self.tile_m
        x0 = self.origin_m
        lines = []
        for i in range(self.tiles_per_side):
            for j in range(self.tiles_per_side):
                mu = float(self._mu[i, j])
                lines.append(
                    _slab_xml(
                        f"tile_{i}_{j}", x0 + (i + 0.5) * self.tile_m, x0 + (j + 0.5) * self.tile_m,
                        half, half, mu, _grey(mu, self.mu_min, self.mu_max),
                    )
                )
        return "\n".join(lines)


@dataclass(frozen=True)
class PatchFloor:
    """Two friction regions split by the line x = line_x_m (MuJoCo world x).

    ``mu_before`` for x < line_x_m, ``mu_after`` for x >= line_x_m; each region is a box
    extending ``extent_m`` from the origin in every direction.
    """

    mu_before: float = 0.3
    mu_after: float = 0.2
    line_x_m: float = 2.0
    extent_m: float = 15.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "mu_before", _check_mu("mu_before", self.mu_before))
        object.__setattr__(self, "mu_after", _check_mu("mu_after", self.mu_after))
        if not (math.isfinite(self.extent_m) and self.extent_m > abs(self.line_x_m)):
            raise ValueError(f"extent_m: expected a half width beyond |line_x_m| = {abs(self.line_x_m)}, got {self.extent_m!r}")

    def mu_at(self, x_m: float, y_m: float) -> float:
        return self.mu_before if x_m < self.line_x_m else self.mu_after

    def contact_geoms(self) -> list[tuple[str, float]]:
        return [("patch_before", self.mu_before), ("patch_after", self.mu_after)]

    def geoms_xml(self) -> str:
        e, line = self.extent_m, self.line_x_m
        lo, hi = sorted((self.mu_before, self.mu_after))
        before_half = 0.5 * (line + e)
        after_half = 0.5 * (e - line)
        return "\n".join(
            [
                _slab_xml("patch_before", -e + before_half, 0.0, before_half, e, self.mu_before, _grey(self.mu_before, lo, hi)),
                _slab_xml("patch_after", line + after_half, 0.0, after_half, e, self.mu_after, _grey(self.mu_after, lo, hi)),
            ]
        )
