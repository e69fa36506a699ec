"""The simulator's friction floor as plain rectangles, for viewers (the Rerun sink's 3D view).

The composition root (:mod:`sttw_stack.app.plugins`) hands these to the Rerun sink
(:mod:`sttw_stack.telemetry.rerun_sink`) for the simulator's back-ends, so telemetry never
imports the simulator. The floor is built exactly as the run builds it
(:meth:`sim_bridge.plant.sim_config.SimIoOptions.build_floor`, the run's seed), so the tiles
drawn are the tiles driven on.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from sim_bridge.plant.floors import PatchFloor, TileFloor
from sim_bridge.plant.sim_config import SimIoOptions
from sttw_stack.core.config import RunFacts

#: Half width (m) of the square around the start that is drawn: drift circles have radii of about
#: 1-5 m around points near the start, and a viewer frames what is drawn (the 16 m tile square
#: would leave the bike a speck).
VIEW_HALF_WIDTH_M = 5.0

#: One rectangle: (centre X, centre Y, half size X, half size Y, mu), metres, paper world frame.
Rectangle = tuple[float, float, float, float, float]


def floor_rectangles(io_options: Mapping[str, Any], facts: RunFacts) -> list[Rectangle]:
    """The friction regions of the simulated floor ``[io]`` (``io_options``) describes, in the paper's
    world frame (X forward, Y right), within :data:`VIEW_HALF_WIDTH_M` of the start (tiles that
    reach into that square are drawn whole).

    Floors are MuJoCo objects (y left, :mod:`sim_bridge.plant.floors`); the truth's positions are the
    paper's (``y_m = -y``, :mod:`sim_bridge.plant.truth`), so Y is mirrored here to match them.
    """
    keys = {f.name for f in dataclasses.fields(SimIoOptions)}
    options = SimIoOptions(**{k: v for k, v in io_options.items() if k in keys})
    floor = options.build_floor(facts.vehicle.friction_coefficient, facts.seed)
    w = VIEW_HALF_WIDTH_M
    if isinstance(floor, TileFloor):
        half, x0, n = 0.5 * floor.tile_m, floor.origin_m, floor.tiles_per_side
        mu = floor.mu_grid
        centres = [
            (i, j, x0 + (i + 0.5) * floor.tile_m, x0 + (j + 0.5) * floor.tile_m)
            for i in range(n)
            for j in range(n)
        ]
        return [
            (cx, -cy, half, half, float(mu[i, j]))
            for i, j, cx, cy in centres
            if abs(cx) - half < w and abs(cy) - half < w
        ]
    if isinstance(floor, PatchFloor):
        e, line = min(floor.extent_m, w), floor.line_x_m
        if not -e < line < e:  # the line is outside the drawn square: one region
            mu = floor.mu_before if line >= e else floor.mu_after
            return [(0.0, 0.0, e, e, mu)]
        before, after = 0.5 * (line + e), 0.5 * (e - line)
        return [(-e + before, 0.0, before, e, floor.mu_before), (line + after, 0.0, after, e, floor.mu_after)]
    return [(0.0, 0.0, w, w, float(floor.mu_at(0.0, 0.0)))]
